"""Synthesis jobs, the worker side: the RQ chunk function, its failure callback, the input cache.

``run_chunk(job_id, chunk)`` synthesises one shard of a job (see
``services.synth.jobs`` for the job state it reads and moves); the chunk that
completes the job writes its manifest (``finalise_job``). The API enqueues
these functions by import path and never imports this module.
"""

from __future__ import annotations

import logging
import time
from collections import Counter, OrderedDict
from collections.abc import Callable
from pathlib import Path

import redis
from rq import get_current_job
from rq.exceptions import AbandonedJobError
from rq.job import Job

from services.common.redact import redact_paths
from services.synth.config import Settings, get_settings
from services.synth.feed import drop_queued_chunks, feed
from services.synth.jobs import job_key, mark_chunk_done, record_error, resolve_spec_paths, transition
from services.synth.schemas import JobState, SynthesisSpec
from shared.errors import DataSourceError, InvalidInputError
from shared.matching import build_index
from shared.paths import check_tree_under
from shared.mocap import build_library
from shared.shards import SHARD_SUFFIX, TMP_MARK, chunk_range, code_version, shard_name, write_manifest
from shared.annotations import image_folders  # the json readers' own search rule
from shared.sources import load_pool
from shared.synthesis import write_shard

log = logging.getLogger(__name__)


class InputCache:
    """Loaded pose libraries and matcher-ready pools, kept across chunks in one worker process.

    Keyed by the resolved (format, path) source lists (and the pool options),
    least recently used first out. ``loads`` counts actual loads per kind, so
    a test can check that a second chunk of the same job loaded nothing.
    """

    def __init__(self, maxsize: int = 2) -> None:
        self.maxsize = maxsize
        #: When set, every source is checked to lie wholly under it before it is loaded.
        self.root: Path | None = None
        self._items: OrderedDict[tuple, object] = OrderedDict()
        self.loads: Counter[str] = Counter()

    def get(self, kind: str, key: tuple, load: Callable[[], object]) -> object:
        full_key = (kind, *key)
        if full_key in self._items:
            self._items.move_to_end(full_key)
            return self._items[full_key]
        t0 = time.perf_counter()
        value = load()
        self.loads[kind] += 1
        log.info("loaded %s %s: %d entries in %.2f s", kind, key, len(value), time.perf_counter() - t0)
        self._items[full_key] = value
        while len(self._items) > 2 * self.maxsize:  # a library and a pool per source set
            self._items.popitem(last=False)
        return value

    def check(self, sources: list[tuple[str, Path]]) -> None:
        """Every file a loader may open for ``sources`` resolves under the root (PathOutsideRootError)."""
        if self.root is None:
            return
        for fmt, path in sources:
            folders = [path]
            if fmt in ("coco", "mpii") and path.is_file():  # the image folders the json readers search
                folders = [path, *image_folders(path, None)]
            for folder in folders:
                check_tree_under(self.root, folder)

    def library(self, sources: list[tuple[str, Path]]):
        def load():
            self.check(sources)
            return build_library(sources)
        return self.get("library", tuple((f, str(p)) for f, p in sources), load)

    def index(self, sources: list[tuple[str, Path]], mirror: bool, max_images: int | None):
        def load():
            self.check(sources)
            return build_index(load_pool(sources, mirror=mirror, max_images=max_images))
        return self.get("index", (tuple((f, str(p)) for f, p in sources), mirror, max_images), load)

    def clear(self) -> None:
        self._items.clear()
        self.loads.clear()


# One per process: SynthWorker runs chunks in the worker process itself, so
# this outlives a chunk. The worker sets maxsize from SYNTH_CACHE_SIZE.
INPUTS = InputCache()


def _connection(settings: Settings) -> redis.Redis:
    job = get_current_job()
    return job.connection if job is not None else redis.Redis.from_url(settings.redis_url)


def run_chunk(job_id: str, chunk: int) -> dict:
    """RQ job: synthesise chunk ``chunk`` of job ``job_id`` into its shard.

    Returns {"shard", "images", "seconds"} or {"skipped": state} when the job
    is already cancelled, failed or gone. Raises DataSourceError when a source
    is missing or unreadable (the failure callback fails the job).
    """
    settings = get_settings()
    conn = _connection(settings)
    t0 = time.time()
    state = transition(conn, job_id, JobState.running, (JobState.queued,), started_at=t0)
    if state is not JobState.running:
        log.info("job %s chunk %d skipped: job is %s", job_id, chunk, state and state.value)
        return {"skipped": state.value if state else "missing"}
    h = conn.hmget(job_key(job_id), "spec", "total", "num_chunks")
    spec = SynthesisSpec.model_validate_json(h[0])
    total, num_chunks = int(h[1]), int(h[2])
    mocap, images, output = resolve_spec_paths(spec, settings)
    INPUTS.root = settings.data_root
    library = INPUTS.library(mocap)
    index = INPUTS.index(images, spec.mirror, spec.max_images)

    start, stop = chunk_range(chunk, spec.shard_size, total)
    path = output / shard_name(chunk)
    count = write_shard(path, library, index, spec.seed, spec.num_poses, spec.views_per_pose, start, stop)
    seconds = time.time() - t0
    done = mark_chunk_done(conn, job_id, chunk, count, seconds, settings.job_ttl_s)
    feed(conn, settings, job_id)
    if done == num_chunks:
        finalise_job(conn, job_id, settings, output,
                     inputs={"library_poses": len(library), "pool_entries": len(index.pool)})
    return {"shard": path.name, "images": count, "seconds": round(seconds, 3)}


def finalise_job(conn: redis.Redis, job_id: str, settings: Settings, output: Path | None = None,
                 inputs: dict | None = None) -> dict | None:
    """Write manifest.json and mark the job finished (idempotent; no-op unless the job is running).

    output: the job's output folder as the chunk resolved it (None: resolve
    it here). Returns the manifest written, or None when the job is not running.
    """
    h = conn.hmget(job_key(job_id), "spec", "state", "total", "num_chunks")
    if h[1] is None or h[1].decode() != JobState.running.value:
        return None
    spec = SynthesisSpec.model_validate_json(h[0])
    total, num_chunks = int(h[2]), int(h[3])
    if output is None:
        output = resolve_spec_paths(spec, settings, check_exists=False)[2]
    shards = [output / shard_name(c) for c in range(num_chunks)]
    missing = [s.name for s in shards if not s.is_file()]
    if missing:
        raise DataSourceError(spec.output, f"finished chunks but shards missing: {missing[:5]}")
    # Leftovers of chunks whose worker died mid-shard: never visible as shards, but clutter.
    for tmp in output.glob(f"shard-*{SHARD_SUFFIX}{TMP_MARK}*"):
        tmp.unlink(missing_ok=True)
    counts = {"images": total, "shards": num_chunks, "num_poses": spec.num_poses,
              "views_per_pose": spec.views_per_pose, **(inputs or {})}
    manifest = write_manifest(output, spec.model_dump(mode="json"), counts, shards, code_version())
    manifest_path = f"{spec.output}/manifest.json"
    transition(conn, job_id, JobState.finished, (JobState.running,), ended_at=time.time(),
               manifest=manifest_path)
    log.info("job %s finished: %d images in %d shards", job_id, total, num_chunks)
    return manifest


# Errors that a retry cannot fix: the same files give the same answer.
PERMANENT_ERRORS = (DataSourceError, InvalidInputError)


def on_chunk_failure(job: Job, connection: redis.Redis, exc_type, exc_value, tb) -> None:
    """RQ failure callback of a chunk (an exception, a timeout, or an abandoned run).

    Records the error in the job status. A permanent error (missing or bad
    source) fails the job at once; any other error fails it when the chunk
    has no retries left. A failed job's queued chunks are dropped.
    """
    job_id, chunk = job.args
    try:
        if isinstance(exc_value, PERMANENT_ERRORS):
            # RQ reads retries_left after this callback: 0 means no retry of a doomed chunk.
            job.retries_left = 0
        attempts_left = job.retries_left or 0
        if isinstance(exc_value, AbandonedJobError):
            message = "worker died while running the chunk (abandoned)"
        else:
            settings = get_settings()
            message = redact_paths(f"{exc_type.__name__}: {exc_value}", [settings.data_root.resolve(),
                                   settings.output_root.resolve(), settings.data_root, settings.output_root])
        record_error(connection, job_id, chunk, message, attempts_left, get_settings().job_ttl_s)
        if attempts_left == 0:
            state = transition(connection, job_id, JobState.failed, (JobState.queued, JobState.running),
                               ended_at=time.time(), failure=f"chunk {chunk}: {message}")
            if state is JobState.failed:
                drop_queued_chunks(connection, job_id)
    except redis.RedisError:
        log.exception("job %s chunk %d: could not record failure", job_id, chunk)
