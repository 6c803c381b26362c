"""Real-component helpers for tests: the locations of the repo, the fixtures and
../shared/data, the Redis URL, an in-process RQ burst worker that gives the
signal handlers back, and (from ``scripts.processes``) free ports, a uvicorn
server in a subprocess and a clean stop of a child process."""

from __future__ import annotations

import os
import signal
from pathlib import Path

from rq import Worker

from scripts.processes import free_port, redis_server, restart_redis, stop_process, uvicorn_server

__all__ = ["FIXTURES", "REDIS_URL", "REPO", "SHARED_DATA", "burst", "free_port", "redis_server", "restart_redis",
           "stop_process", "uvicorn_server"]

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
FIXTURES = REPO / "tests" / "fixtures"
REDIS_URL = os.environ.get("TEST_REDIS_URL", "redis://127.0.0.1:6379")


def burst(worker: Worker) -> bool:
    """Run ``worker`` in this process until its queues are empty; returns whether it did any work.

    An RQ worker installs its own SIGINT and SIGTERM handlers; the test
    process gets its own back, so that no later test inherits the worker's.
    """
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return worker.work(burst=True, logging_level="WARNING")
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
