"""Fixtures of the synth service tests: real roots in tmp_path, real Redis, real workers."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
import redis

from services.synth import chunks
from services.synth.config import Settings, get_settings
from services.synth.worker import build_worker
from tests.services.synth.support import SYNTH_FIXTURE
from tests.support import burst


@pytest.fixture
def data_root(tmp_path) -> Path:
    """A data root holding a copy of tests/fixtures/synth (a symlink would lead outside it)."""
    root = tmp_path / "data"
    for name in ("mocap", "lsp"):
        shutil.copytree(SYNTH_FIXTURE / name, root / name)
    return root


@pytest.fixture
def synth_env(tmp_path, data_root, redis_url) -> dict[str, str]:
    """SYNTH_* variables for a service on the fixture roots and this test's Redis DB.

    Heartbeats and maintenance are short so that recovery from a killed
    worker happens within a second or two.
    """
    return {"SYNTH_REDIS_URL": redis_url, "SYNTH_DATA_ROOT": str(data_root),
            "SYNTH_OUTPUT_ROOT": str(tmp_path / "out"), "SYNTH_HEARTBEAT_S": "0.3",
            "SYNTH_MAINTENANCE_S": "1", "SYNTH_CHUNK_TIMEOUT_S": "120"}


@pytest.fixture
def settings(synth_env, monkeypatch) -> Settings:
    """The Settings that in-process code (jobs, burst workers) sees, from ``synth_env``."""
    for key in [k for k in os.environ if k.startswith("SYNTH_")]:
        monkeypatch.delenv(key)
    for key, value in synth_env.items():
        monkeypatch.setenv(key, value)
    get_settings.cache_clear()
    chunks.INPUTS.clear()
    yield get_settings()
    get_settings.cache_clear()
    chunks.INPUTS.clear()


@pytest.fixture
def conn(settings) -> redis.Redis:
    c = redis.Redis.from_url(settings.redis_url)
    yield c
    c.close()


@pytest.fixture
def work(settings, conn) -> Callable[[], bool]:
    """Run an in-process burst worker until the synth queue is empty; returns whether it worked.

    The worker (and the chunks it runs) read the Settings current at the call.
    """
    return lambda: burst(build_worker(get_settings(), conn))
