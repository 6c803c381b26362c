"""Faults injected by pid into processes the test started: a Redis server of its own (SIGSTOP, restart),
the API under uvicorn, real worker processes."""

from __future__ import annotations

import signal
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
import redis
from rq.job import Job

from services.synth import jobs
from services.synth.schemas import SynthesisSpec
from tests.services.synth.support import assert_problem, fixture_spec, start_worker, wait_for
from tests.support import redis_server, restart_redis, stop_process, uvicorn_server

APP = "services.synth.api:app"


@pytest.fixture
def own_redis():
    """(URL, [process]) of a Redis server only this test uses."""
    with redis_server() as server:
        yield server


@pytest.fixture
def stalled_api(own_redis, synth_env):
    """The API on the test's own Redis; yields (base URL, Redis URL, Redis process list)."""
    url, procs = own_redis
    with uvicorn_server(APP, {**synth_env, "SYNTH_REDIS_URL": url}) as base:
        yield base, url, procs


def timed(call):
    t0 = time.monotonic()
    r = call()
    return r, time.monotonic() - t0


def test_submit_during_a_redis_stall_leaves_no_job_and_no_lock(stalled_api):
    base, url, procs = stalled_api
    procs[-1].send_signal(signal.SIGSTOP)
    try:
        r, seconds = timed(lambda: httpx.post(f"{base}/synthesize", json=fixture_spec(output="hang1"), timeout=60))
        assert_problem(r, 503, "store-unavailable")
        assert seconds < 10  # two short socket timeouts, not 3 x 10 s
    finally:
        procs[-1].send_signal(signal.SIGCONT)
    time.sleep(0.5)  # Redis runs what was buffered while it was stopped
    conn = redis.Redis.from_url(url)
    assert conn.keys("synth:job:*") == [] and conn.keys("synth:output:*") == []
    r = httpx.post(f"{base}/synthesize", json=fixture_spec(output="hang1"), timeout=10)
    assert r.status_code == 202, r.text
    assert httpx.get(r.headers["location"], timeout=10).json()["state"] == "queued"


def test_healthz_answers_at_once_while_redis_is_stalled(stalled_api):
    base, _, procs = stalled_api
    procs[-1].send_signal(signal.SIGSTOP)
    try:
        # Clients made beforehand: the time is the server's, not the test's own connection set-up.
        with (ThreadPoolExecutor(60) as pool, httpx.Client(timeout=60, limits=httpx.Limits(max_connections=100)) as
              flood, httpx.Client(timeout=30) as probe):
            probe.get(f"{base}/healthz")
            gets = [pool.submit(timed, lambda: flood.get(f"{base}/synthesize/{'0' * 32}")) for _ in range(60)]
            time.sleep(0.5)  # the GETs now hold the server's thread pool
            health, seconds = timed(lambda: probe.get(f"{base}/healthz"))
            assert health.status_code == 200 and seconds < 2
            head = probe.head(f"{base}/healthz")
            assert head.status_code == 200
            answers = [g.result() for g in gets]
    finally:
        procs[-1].send_signal(signal.SIGCONT)
    for r, seconds in answers:
        assert_problem(r, 503, "store-unavailable")
    assert max(s for _, s in answers) < 20  # 60 requests over 40 threads, each at most ~4 s


def test_large_job_is_submitted_and_cancelled_quickly_with_compact_state(stalled_api):
    base, url, _ = stalled_api
    conn = redis.Redis.from_url(url)
    before = conn.info("memory")["used_memory"]
    spec = fixture_spec(num_poses=10_000, views_per_pose=1, shard_size=1, output="many")  # the default cap
    r, submit_s = timed(lambda: httpx.post(f"{base}/synthesize", json=spec, timeout=120))
    assert r.status_code == 202, r.text
    assert r.json()["num_chunks"] == 10_000 and submit_s < 5
    assert len(conn.keys("rq:job:*")) <= 128  # one window of chunks, not 10,000
    assert conn.info("memory")["used_memory"] - before < 2_000_000
    r, cancel_s = timed(lambda: httpx.delete(r.headers["location"], timeout=120))
    assert r.status_code == 202 and r.json()["state"] == "cancelled" and cancel_s < 5
    assert conn.keys("rq:job:*") == [] and conn.llen("rq:queue:synth") == 0


def test_too_many_chunks_are_refused_by_default(stalled_api):
    base, _, _ = stalled_api
    spec = fixture_spec(num_poses=100_000, views_per_pose=1, shard_size=1)
    body = assert_problem(httpx.post(f"{base}/synthesize", json=spec, timeout=60), 422, "invalid-spec")
    assert "SYNTH_MAX_CHUNKS" in body["detail"] and body["maximum"] == 10_000


def test_redis_restart_under_live_workers_gives_no_false_abandonment(own_redis, synth_env, settings, tmp_path):
    url, procs = own_redis
    # A lease of 3 s, so that a loaded machine does not starve it; the idle worker looks every second.
    env = {**synth_env, "SYNTH_REDIS_URL": url, "SYNTH_HEARTBEAT_S": "1.0"}
    workers = [start_worker(env, tmp_path / f"worker-{i}.log") for i in (1, 2)]
    try:
        conn = redis.Redis.from_url(url)
        wait_for(lambda: len(conn.smembers("rq:workers")) == 2, 60, "two workers to register")
        restart_redis(url, procs)  # an empty Redis: the workers' records are gone, the workers are not
        time.sleep(2)  # the workers reconnect
        spec = fixture_spec(num_poses=6, views_per_pose=50, shard_size=300)  # one chunk of several seconds
        job_id = jobs.submit_job(conn, settings, SynthesisSpec(**spec))
        status = wait_for(lambda: (s := jobs.get_status(conn, job_id)).state.is_terminal and s, 120,
                          "the job to end", interval_s=0.2)
    finally:
        for proc in workers:
            stop_process(proc)
    assert status.state.value == "finished", status
    assert status.errors == []
    # The idle worker's maintenance ran during the chunk, and never took it for abandoned:
    # no retry was used, it ran once.
    assert status.timings.chunk_s > 2 * settings.maintenance_s
    chunk = Job.fetch(jobs.chunk_job_id(job_id, 0), connection=conn)
    assert chunk.retries_left == settings.chunk_retries
    logs = "".join((tmp_path / f"worker-{i}.log").read_text() for i in (1, 2))
    assert logs.count(f"chunk 0/1 ({jobs.chunk_job_id(job_id, 0)})") == 1, logs[-3000:]
