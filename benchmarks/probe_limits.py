"""The hostile-client probe, measured: ``python -m benchmarks.probe_limits [--skip-infer] [--skip-synth]``.

Starts its own Redis server, the synth API and the infer app (the default
model, default limits) as child processes and prints one table:

- synth: the time of a POST of the largest allowed job (SYNTH_MAX_CHUNKS
  chunks of one image) and of its DELETE, the Redis memory the job adds, the
  answer to a job over the chunk cap; with the Redis server stopped (SIGSTOP):
  the time of a POST (503) and of /healthz while 60 GETs wait on Redis;
- infer: the resident memory of the process and the p50 of a normal request
  (a 220 px JPEG crop), alone, under 4 clients sending a 6300x6300 flat PNG
  (113 KB), and under 40 concurrent 9.6 MB uploads.

The figures depend on the machine; they are for comparison, not promises.
"""

from __future__ import annotations

import argparse
import shutil
import signal
import statistics
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import cv2
import httpx
import numpy as np
import redis

from scripts.processes import REPO, child_process, free_port, redis_server, uvicorn_server

FIXTURE = REPO / "tests" / "fixtures" / "synth"
SPEC = {"mocap_sources": [{"format": "bvh", "path": "mocap/walk.bvh"}],
        "image_sources": [{"format": "lsp", "path": "lsp"}], "num_poses": 10_000, "views_per_pose": 1,
        "shard_size": 1, "output": "many"}


def timed(call):
    t0 = time.perf_counter()
    r = call()
    return r, time.perf_counter() - t0


def probe_synth(tmp: Path) -> list[tuple[str, str]]:
    for name in ("mocap", "lsp"):
        shutil.copytree(FIXTURE / name, tmp / "data" / name)
    rows = []
    with redis_server() as (url, procs):
        env = {"SYNTH_REDIS_URL": url, "SYNTH_DATA_ROOT": str(tmp / "data"), "SYNTH_OUTPUT_ROOT": str(tmp / "out")}
        with uvicorn_server("services.synth.api:app", env) as base:
            conn = redis.Redis.from_url(url)
            before = conn.info("memory")["used_memory"]
            r, submit_s = timed(lambda: httpx.post(f"{base}/synthesize", json=SPEC, timeout=120))
            added = conn.info("memory")["used_memory"] - before
            d, cancel_s = timed(lambda: httpx.delete(r.headers["location"], timeout=120))
            rows += [("synth POST, 10,000 chunks (the cap)", f"{r.status_code} in {submit_s * 1e3:.0f} ms"),
                     ("synth Redis memory added by it", f"{added / 1e6:.2f} MB"),
                     ("synth DELETE of it", f"{d.status_code} in {cancel_s * 1e3:.0f} ms")]
            big = {**SPEC, "num_poses": 100_000, "output": "more"}
            r, s = timed(lambda: httpx.post(f"{base}/synthesize", json=big, timeout=120))
            rows.append(("synth POST, 100,000 chunks", f"{r.status_code} in {s * 1e3:.0f} ms"))
            rows += stalled(base, procs[-1])
    return rows


def stalled(base: str, redis_proc) -> list[tuple[str, str]]:
    redis_proc.send_signal(signal.SIGSTOP)
    try:
        r, post_s = timed(lambda: httpx.post(f"{base}/synthesize", json={**SPEC, "output": "hang1"}, timeout=60))
        # Clients made beforehand: the time is the server's, not the client's own connection set-up.
        with (ThreadPoolExecutor(60) as pool, httpx.Client(timeout=60, limits=httpx.Limits(max_connections=100)) as
              flood, httpx.Client(timeout=60) as probe):
            probe.get(f"{base}/healthz")
            gets = [pool.submit(timed, lambda: flood.get(f"{base}/synthesize/{'0' * 32}")) for _ in range(60)]
            time.sleep(0.5)
            h, health_s = timed(lambda: probe.get(f"{base}/healthz"))
            answers = [g.result() for g in gets]
    finally:
        redis_proc.send_signal(signal.SIGCONT)
    slowest = max(s for _, s in answers)
    return [("synth POST, Redis stopped", f"{r.status_code} in {post_s:.2f} s"),
            ("synth /healthz, Redis stopped, 60 GETs waiting", f"{h.status_code} in {health_s * 1e3:.0f} ms"),
            ("synth slowest of the 60 GETs", f"{answers[0][0].status_code} in {slowest:.2f} s")]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


@contextmanager
def infer_app():
    """The infer app on the default model; yields (base URL, pid)."""
    port = free_port()
    args = [sys.executable, "-m", "uvicorn", "services.infer.app:app", "--host", "127.0.0.1", "--port", str(port),
            "--log-level", "warning"]
    with child_process(args, {"INFER_INTRA_OP_THREADS": "1"}) as proc:
        base = f"http://127.0.0.1:{port}"
        for _ in range(600):
            try:
                if httpx.get(f"{base}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        yield base, proc.pid


def p50_under(base: str, pid: int, flood, clients: int, n: int = 40) -> tuple[float, float, dict]:
    """p50 of normal requests (ms), peak RSS (MB) and the flood's answer statuses, with ``clients`` flooding."""
    crop = cv2.imencode(".jpg", cv2.resize(cv2.imread(str(FIXTURE / "lsp" / "images" / "im00001.jpg")),
                                           (220, 220)))[1].tobytes()
    stop, statuses, peak = threading.Event(), {}, [rss_mb(pid)]

    def flooder():
        with httpx.Client(timeout=120) as c:
            while not stop.is_set():
                code = c.post(f"{base}/estimate", files={"image": ("x", flood(), "application/octet-stream")}
                              ).status_code
                statuses[code] = statuses.get(code, 0) + 1

    threads = [threading.Thread(target=flooder, daemon=True) for _ in range(clients)]
    for t in threads:
        t.start()
    times = []
    with httpx.Client(timeout=120) as c:
        for _ in range(n):
            _, s = timed(lambda: c.post(f"{base}/estimate", files={"image": ("c.jpg", crop, "image/jpeg")}))
            times.append(s * 1e3)
            peak.append(rss_mb(pid))
    stop.set()
    for t in threads:
        t.join()
    return statistics.median(times), max(peak), statuses


def probe_infer() -> list[tuple[str, str]]:
    png = cv2.imencode(".png", np.full((6300, 6300, 3), (90, 120, 150), np.uint8))[1].tobytes()
    big = cv2.imencode(".jpg", cv2.resize(cv2.imread(str(FIXTURE / "lsp" / "images" / "im00001.jpg")),
                                          (220, 220)))[1].tobytes() + b"\0" * 9_600_000
    rows = []
    with infer_app() as (base, pid):
        rows.append(("infer RSS at rest", f"{rss_mb(pid):.0f} MB"))
        p50, peak, _ = p50_under(base, pid, lambda: b"", 0)
        rows.append(("infer normal p50 alone", f"{p50:.1f} ms (RSS {peak:.0f} MB)"))
        p50, peak, st = p50_under(base, pid, lambda: png, 4)
        rows.append((f"infer normal p50, 4 clients of a {len(png) // 1000} KB 6300x6300 PNG",
                     f"{p50:.1f} ms, peak RSS {peak:.0f} MB, flood answers {st}"))
        p50, peak, st = p50_under(base, pid, lambda: big, 40)
        rows.append(("infer normal p50, 40 clients of 9.6 MB uploads",
                     f"{p50:.1f} ms, peak RSS {peak:.0f} MB, flood answers {st}"))
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-synth", action="store_true")
    parser.add_argument("--skip-infer", action="store_true")
    args = parser.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        if not args.skip_synth:
            rows += probe_synth(Path(tmp))
    if not args.skip_infer:
        rows += probe_infer()
    width = max(len(k) for k, _ in rows)
    print(f"| {'what'.ljust(width)} | figure |\n|{'-' * (width + 2)}|--------|")
    for k, v in rows:
        print(f"| {k.ljust(width)} | {v} |")


if __name__ == "__main__":
    main()
