"""Fixtures shared by all tests: a real Redis database per test, data locations."""

from __future__ import annotations

import itertools

import pytest
import redis

from tests.support import REDIS_URL, SHARED_DATA

# Database 0 is left to people; tests take 1..15 in turn and flush them.
_DB_INDEXES = itertools.cycle(range(1, 16))


@pytest.fixture
def redis_url() -> str:
    """URL of an empty Redis database reserved for this test (flushed before and after)."""
    db = next(_DB_INDEXES)
    url = f"{REDIS_URL}/{db}"
    conn = redis.Redis.from_url(url)
    try:
        conn.ping()
    except redis.ConnectionError:
        pytest.fail(f"no Redis at {REDIS_URL}: start one (see README, 'make test' starts it)")
    conn.flushdb()
    yield url
    conn.flushdb()
    conn.close()


@pytest.fixture(scope="session")
def shared_data():
    """Path of ../shared/data; tests that need it skip when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is absent")
    return SHARED_DATA
