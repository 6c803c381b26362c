"""Real-component helpers for tests: the locations of the repo, the fixtures and
../shared/data, the Redis URL, and (from ``scripts.processes``) free ports, a
uvicorn server in a subprocess and a clean stop of a child process."""

from __future__ import annotations

import os
from pathlib import Path

from scripts.processes import free_port, stop_process, uvicorn_server

__all__ = ["FIXTURES", "REDIS_URL", "REPO", "SHARED_DATA", "free_port", "stop_process", "uvicorn_server"]

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
FIXTURES = REPO / "tests" / "fixtures"
REDIS_URL = os.environ.get("TEST_REDIS_URL", "redis://127.0.0.1:6379")
