"""Job functions against a real Redis, run directly or through a real in-process burst worker."""

from __future__ import annotations

import json
from typing import get_args

import pytest
import redis
from redis.backoff import NoBackoff
from redis.retry import Retry
from rq import Queue
from rq.job import Job

from services.synth import chunks, jobs
from services.synth.schemas import ImageSource, JobState, MocapSource, SynthesisSpec
from shared.errors import DataSourceError, InvalidInputError, PathOutsideRootError
from shared.mocap import MOCAP_FORMATS
from shared.shards import chunk_range, code_version, iter_shard, list_shards, sha256_file
from shared.sources import FORMATS
from shared.synthesis import sample_key
from tests.services.synth.support import check_sample, fixture_spec


def submit(conn, settings, **overrides) -> tuple[str, SynthesisSpec]:
    spec = SynthesisSpec(**fixture_spec(**overrides))
    return jobs.submit_job(conn, settings, spec), spec


def test_spec_formats_are_the_loaders_formats():
    assert set(get_args(ImageSource.model_fields["format"].annotation)) == set(FORMATS)
    assert set(get_args(MocapSource.model_fields["format"].annotation)) == set(MOCAP_FORMATS)


@pytest.mark.parametrize("poses,views,shard,chunks", [(4, 5, 8, 3), (4, 4, 8, 2), (1, 1, 1000, 1), (3, 180, 1000, 1)])
def test_number_of_chunks_is_the_ceiling(poses, views, shard, chunks):
    spec = SynthesisSpec(**fixture_spec(num_poses=poses, views_per_pose=views, shard_size=shard))
    assert spec.num_chunks == chunks
    assert sum(b - a for a, b in (chunk_range(c, shard, spec.total_images) for c in range(chunks))) \
        == poses * views


def test_submit_puts_job_and_every_chunk_in_redis(conn, settings):
    job_id, spec = submit(conn, settings)
    queue = Queue(settings.queue, connection=conn)
    assert queue.job_ids == [jobs.chunk_job_id(job_id, c) for c in range(3)]
    chunk = Job.fetch(jobs.chunk_job_id(job_id, 2), connection=conn)
    assert chunk.args == (job_id, 2) and chunk.retries_left == settings.chunk_retries
    assert chunk.timeout == settings.chunk_timeout_s
    status = jobs.get_status(conn, job_id)
    assert status.state is JobState.queued and status.spec == spec
    assert [s.job_id for s in jobs.list_jobs(conn, settings)] == [job_id]


def test_submit_with_redis_down_raises_and_keeps_nothing(settings, tmp_path):
    dead = redis.Redis(host="127.0.0.1", port=1, retry=Retry(NoBackoff(), 0))
    with pytest.raises(redis.ConnectionError):
        jobs.submit_job(dead, settings, SynthesisSpec(**fixture_spec()))
    assert not (settings.output_root / "run-a").exists()


@pytest.mark.parametrize("overrides,error", [
    ({"mocap_sources": [{"format": "bvh", "path": "../mocap"}]}, PathOutsideRootError),
    ({"image_sources": [{"format": "coco", "path": "coco/none.json"}]}, DataSourceError),
    ({"num_poses": 10**9}, InvalidInputError),
    ({"shard_size": 10**9}, InvalidInputError),
])
def test_submit_refuses_bad_specs_before_writing_to_redis(conn, settings, overrides, error):
    with pytest.raises(error):
        submit(conn, settings, **overrides)
    assert conn.dbsize() == 0


def test_listing_is_newest_first(conn, settings):
    ids = [submit(conn, settings, output=f"o{i}")[0] for i in range(3)]
    assert [s.job_id for s in jobs.list_jobs(conn, settings)] == ids[::-1]


def test_status_of_unknown_job_raises(conn):
    with pytest.raises(jobs.UnknownJobError):
        jobs.get_status(conn, "0" * 32)


def test_chunk_run_twice_rewrites_the_same_bytes_and_counts_once(conn, settings, work):
    job_id, _ = submit(conn, settings)
    shard = settings.output_root / "run-a" / "shard-00001.tar"
    result = chunks.run_chunk(job_id, 1)
    assert (result["shard"], result["images"]) == (shard.name, 8)
    first = sha256_file(shard)
    chunks.run_chunk(job_id, 1)
    assert sha256_file(shard) == first
    status = jobs.get_status(conn, job_id)
    assert status.state is JobState.running
    assert (status.progress.done, status.progress.chunks_done, status.shards) == (8, 1, [shard.name])
    work()  # runs chunks 0, 1 (a third time) and 2
    status = jobs.get_status(conn, job_id)
    assert status.state is JobState.finished
    assert (status.progress.done, status.progress.chunks_done) == (20, 3)
    assert sha256_file(shard) == first


def test_chunk_holds_the_global_image_numbers_of_its_range(conn, settings):
    job_id, _ = submit(conn, settings)
    chunks.run_chunk(job_id, 2)
    samples = list(iter_shard(settings.output_root / "run-a" / "shard-00002.tar"))
    assert [k for k, _, _ in samples] == [sample_key(n) for n in range(16, 20)]
    for _, jpeg, label in samples:
        check_sample(jpeg, label)


def test_finished_job_has_a_manifest(conn, settings, work):
    job_id, spec = submit(conn, settings)
    work()
    status = jobs.get_status(conn, job_id)
    out = settings.output_root / "run-a"
    manifest = json.loads((out / "manifest.json").read_text())
    assert status.manifest == "run-a/manifest.json"
    assert manifest["spec"] == spec.model_dump(mode="json")
    assert manifest["shards"] == [{"name": p.name, "sha256": sha256_file(p)} for p in list_shards(out)]
    assert [s["name"] for s in manifest["shards"]] == ["shard-00000.tar", "shard-00001.tar", "shard-00002.tar"]
    assert manifest["counts"]["images"] == 20 and manifest["counts"]["shards"] == 3
    assert manifest["counts"]["library_poses"] >= 1 and manifest["counts"]["pool_entries"] >= 1
    assert manifest["code_version"] == code_version()
    assert status.timings.chunk_s > 0 and status.timings.elapsed_s >= 0


def test_finalising_twice_changes_nothing(conn, settings, work):
    job_id, _ = submit(conn, settings)
    work()
    before = (settings.output_root / "run-a" / "manifest.json").read_bytes()
    assert chunks.finalise_job(conn, job_id, settings) is None  # no longer running: a no-op
    assert (settings.output_root / "run-a" / "manifest.json").read_bytes() == before


def test_cancelled_job_runs_no_more_chunks(conn, settings, work):
    job_id, _ = submit(conn, settings)
    chunks.run_chunk(job_id, 0)
    status, cancelled_now = jobs.cancel_job(conn, settings, job_id)
    assert cancelled_now and status.state is JobState.cancelled and status.shards == ["shard-00000.tar"]
    assert [Job.exists(jobs.chunk_job_id(job_id, c), connection=conn) for c in (1, 2)] == [False] * 2
    assert chunks.run_chunk(job_id, 1) == {"skipped": "cancelled"}  # a chunk that raced the cancel
    work()
    assert [p.name for p in list_shards(settings.output_root / "run-a")] == ["shard-00000.tar"]
    assert not (settings.output_root / "run-a" / "manifest.json").exists()
    with pytest.raises(jobs.JobConflictError):
        jobs.cancel_job(conn, settings, submit_and_finish(conn, settings, work))


def submit_and_finish(conn, settings, work) -> str:
    job_id, _ = submit(conn, settings, output="finished")
    work()
    assert jobs.get_status(conn, job_id).state is JobState.finished
    return job_id


def test_missing_source_at_run_time_fails_the_job_once(conn, settings, work):
    job_id, _ = submit(conn, settings)
    (settings.data_root / "lsp").rename(settings.data_root / "lsp-moved")
    work()
    status = jobs.get_status(conn, job_id)
    assert status.state is JobState.failed
    assert "lsp" in status.failure and "not found" in status.failure
    # A missing file stays missing: no retries, and the other chunks are dropped.
    assert [(e.chunk, e.attempts_left) for e in status.errors] == [(0, 0)]
    assert status.shards == [] and status.progress.done == 0


def test_failing_chunk_is_retried_then_fails_the_job(conn, settings, work):
    job_id, _ = submit(conn, settings, num_poses=1, views_per_pose=4, shard_size=4)
    # A file where the output folder should be: writing the shard fails every time.
    settings.output_root.mkdir(parents=True, exist_ok=True)
    (settings.output_root / "run-a").write_text("in the way")
    work()
    status = jobs.get_status(conn, job_id)
    assert status.state is JobState.failed
    retries = settings.chunk_retries
    assert [e.attempts_left for e in status.errors] == list(range(retries, -1, -1))
    assert all(e.chunk == 0 for e in status.errors) and status.failure.startswith("chunk 0: ")
    # The errors name paths relative to the output root, never the server's own paths.
    shown = status.failure + "".join(e.message for e in status.errors)
    assert str(settings.output_root) not in shown and str(settings.output_root.resolve()) not in shown
    assert "run-a" in status.failure
