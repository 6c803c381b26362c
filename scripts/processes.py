"""Child processes for the demo, the benchmarks and the tests: free ports, a
uvicorn app in a subprocess, a Redis server of one's own (to stall or restart
by pid), and a clean stop. One copy, used by all three."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import httpx
import redis

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop_process(proc: subprocess.Popen, timeout_s: float = 15.0) -> None:
    """SIGTERM a child process, SIGKILL it if it is still there after timeout_s, and reap it."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@contextmanager
def child_process(args: Sequence[str], env: dict[str, str] | None = None, log: Path | None = None
                  ) -> Iterator[subprocess.Popen]:
    """Run ``args`` in the repo with the current environment plus ``env``; stop it on exit.

    Its output goes to ``log`` when given, else to a pipe (shown by
    ``uvicorn_server`` when the app fails to start).
    """
    if log is not None:
        log.parent.mkdir(parents=True, exist_ok=True)
        out = open(log, "w")
    else:
        out = subprocess.PIPE
    try:
        proc = subprocess.Popen(list(args), cwd=REPO, env={**os.environ, **(env or {})}, stdout=out,
                                stderr=subprocess.STDOUT, text=True)
    finally:
        if log is not None:
            out.close()  # the child has its own copy
    try:
        yield proc
    finally:
        stop_process(proc)


@contextmanager
def uvicorn_server(app: str, env: dict[str, str] | None = None, ready_path: str = "/healthz",
                   timeout_s: float = 60.0, log: Path | None = None, extra: Sequence[str] = ()) -> Iterator[str]:
    """Run ``uvicorn APP`` on a free loopback port until ``ready_path`` answers below 500; yield its base URL.

    Raises RuntimeError (with the app's output when it went to a pipe) when the
    app exits or is not ready within timeout_s. The app is stopped when the
    block exits.
    """
    port = free_port()
    args = [sys.executable, "-m", "uvicorn", app, "--host", "127.0.0.1", "--port", str(port),
            "--log-level", "warning", *extra]
    with http_server(args, port, env, ready_path, timeout_s, log) as (base, _):
        yield base


@contextmanager
def http_server(args: Sequence[str], port: int, env: dict[str, str] | None = None, ready_path: str = "/healthz",
                timeout_s: float = 60.0, log: Path | None = None) -> Iterator[tuple[str, subprocess.Popen]]:
    """Run the server command ``args`` (listening on 127.0.0.1:``port``) as ``uvicorn_server`` runs uvicorn;
    yields (its base URL, its process)."""
    with child_process(args, env, log) as proc:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + timeout_s
        while True:
            if proc.poll() is not None:
                output = proc.stdout.read() if proc.stdout is not None else f"see {log}"
                raise RuntimeError(f"{' '.join(args[:3])} exited with {proc.returncode}:\n{output}")
            try:
                if httpx.get(base + ready_path, timeout=1.0).status_code < 500:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"{' '.join(args[:3])} did not answer {ready_path} within {timeout_s} s")
            time.sleep(0.1)
        yield base, proc


@contextmanager
def redis_server(port: int | None = None, timeout_s: float = 10.0) -> Iterator[tuple[str, list[subprocess.Popen]]]:
    """A non-persistent ``redis-server`` on a free loopback port; yields (URL, [process]).

    The last process of the list is the live one, this one's child, so a test can SIGSTOP, SIGCONT or SIGKILL
    it by pid, or restart it on the same port with ``restart_redis``.
    """
    port = port or free_port()
    proc = _start_redis(port, timeout_s)
    holder = [proc]
    try:
        yield f"redis://127.0.0.1:{port}", holder
    finally:
        for p in holder:
            stop_process(p)


def _start_redis(port: int, timeout_s: float) -> subprocess.Popen:
    proc = subprocess.Popen(["redis-server", "--port", str(port), "--bind", "127.0.0.1", "--save", "",
                             "--appendonly", "no"], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    conn = redis.Redis(port=port, socket_connect_timeout=0.5)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            conn.ping()
            conn.close()
            return proc
        except redis.ConnectionError:
            if proc.poll() is not None or time.monotonic() > deadline:
                stop_process(proc)
                raise RuntimeError(f"redis-server did not start on port {port}") from None
            time.sleep(0.05)


def restart_redis(url: str, holder: list[subprocess.Popen]) -> subprocess.Popen:
    """SIGKILL the Redis server of ``redis_server`` and start an empty one on the same port."""
    old = holder[-1]
    old.kill()
    old.wait()
    proc = _start_redis(int(url.rsplit(":", 1)[1]), 10.0)
    holder.append(proc)
    return proc


def tree_cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a live process and its live descendants so far (Linux ``/proc``)."""
    ticks = os.sysconf("SC_CLK_TCK")
    total, todo = 0.0, [pid]
    while todo:
        current = todo.pop()
        try:
            fields = Path(f"/proc/{current}/stat").read_text().rsplit(")", 1)[1].split()
            kids = Path(f"/proc/{current}/task/{current}/children").read_text().split()
        except OSError:  # gone meanwhile
            continue
        total += (int(fields[11]) + int(fields[12])) / ticks  # utime, stime (fields 14, 15 of stat)
        todo += [int(k) for k in kids]
    return total
