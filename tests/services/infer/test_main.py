"""``python -m services.infer``: the served entry point, its workers from the settings."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import httpx

from scripts.processes import free_port, http_server
from scripts.fixture_model import example_crop
from tests.services.infer.support import encode
from tests.support import REPO


def children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def environment(pid: int) -> dict[str, str]:
    raw = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    return dict(item.decode().split("=", 1) for item in raw if b"=" in item)


def serve_args(port: int, *extra: str) -> list[str]:
    return [sys.executable, "-m", "services.infer", "--port", str(port), "--log-level", "warning", *extra]


def test_the_entry_point_runs_the_workers_of_its_settings(model_dir: Path) -> None:
    port = free_port()
    env = {"INFER_MODEL_DIR": str(model_dir), "INFER_WORKERS": "2"}
    with http_server(serve_args(port, "--no-access-log"), port, env, "/readyz", timeout_s=120.0) as (base, _):
        answers = [httpx.post(base + "/estimate", params={"k": 2},
                              files={"image": ("c.png", encode(example_crop()), "image/png")}, timeout=30)
                   for _ in range(4)]
        assert [r.status_code for r in answers] == [200] * 4
        assert all(len(r.json()["hypotheses"]) == 2 for r in answers)
        supervisor = next(p for p in children_of_this_test() if str(port) in cmdline(p))
        workers = [p for p in children(supervisor) if "spawn_main" in cmdline(p)]
        assert len(workers) == 2
        assert all(environment(p)["INFER_WORKERS"] == "2" for p in workers)


def test_the_workers_option_overrides_the_setting(model_dir: Path) -> None:
    port = free_port()
    env = {"INFER_MODEL_DIR": str(model_dir), "INFER_WORKERS": "3"}
    with http_server(serve_args(port, "--workers", "1"), port, env, "/readyz", timeout_s=120.0) as (base, _):
        assert httpx.get(base + "/readyz", timeout=10).json() == {"status": "ready"}
        supervisor = next(p for p in children_of_this_test() if str(port) in cmdline(p))
        assert not [p for p in children(supervisor) if "spawn_main" in cmdline(p)]  # it serves itself


def test_the_entry_point_refuses_no_workers(model_dir: Path) -> None:
    done = subprocess.run(serve_args(free_port(), "--workers", "0"), cwd=REPO, capture_output=True, text=True,
                          timeout=60, env={"PATH": "/usr/bin:/bin", "INFER_MODEL_DIR": str(model_dir)})
    assert done.returncode == 2 and "--workers must be at least 1" in done.stderr


def children_of_this_test() -> list[int]:
    import os

    return children(os.getpid())


def cmdline(pid: int) -> str:
    return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
