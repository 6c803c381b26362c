"""Synthesis jobs, the API side: submission, status, listing, cancellation, job state in Redis.

The worker side (the RQ chunk function, its failure callback and the input
cache) is ``services.synth.chunks``. This module names it by import path
only, so the API never imports the synthesis engine (or its numba kernels).

A job of ``total = num_poses * views_per_pose`` images is split into chunks
of one shard each, enqueued on the ``synth`` RQ queue. Chunk ``c`` covers the
image numbers ``[c * shard_size, min((c + 1) * shard_size, total))`` and
writes ``<output>/shard-{c:05d}.tar`` through ShardWriter (temporary name,
atomic rename). Samples depend only on (seed, image number), and the tar bytes
only on the samples, so running a chunk twice rewrites a byte-identical shard.

Job state lives in Redis, next to RQ's own keys:

- ``synth:job:{id}``: a hash (spec, state, counts, timings, failure, manifest);
- ``synth:job:{id}:done``: the set of finished chunk indices. Progress is
  counted when a chunk index is first added, in one Lua script, so a chunk
  that is retried or runs twice never counts twice;
- ``synth:job:{id}:errors``: the latest chunk errors (JSON, capped);
- ``synth:jobs``: a sorted set of job ids by creation time;
- ``synth:output:{resolved output folder}``: which job owns an output folder.

The chunk that brings the done set to ``num_chunks`` finalises the job: it
writes ``manifest.json`` (spec, counts, every shard once, sorted, with its
sha256, and the code version) and moves the state to finished. Finalising is
idempotent, so a re-run of the last chunk does no harm.

Paths in a spec are stored as given (relative); each process resolves them
under its own SYNTH_DATA_ROOT / SYNTH_OUTPUT_ROOT, so hosts may mount the
roots at different places: the API once at submission (``resolve_spec_paths``,
which also checks that the sources exist), a worker once per chunk it runs.
"""

from __future__ import annotations

import logging
import time
import uuid
from pathlib import Path

import redis
from rq import Callback, Queue, Retry
from rq.exceptions import InvalidJobOperation
from rq.job import Job
from rq.job import JobStatus as RqStatus

from services.synth.config import Settings
from services.synth.schemas import ChunkError, JobState, JobStatus, Progress, SynthesisSpec, Timings
from shared.errors import DataSourceError, InvalidInputError, PoseError
from shared.paths import resolve_under
from shared.shards import shard_name

log = logging.getLogger(__name__)

JOBS_KEY = "synth:jobs"
MAX_ERRORS_KEPT = 50
#: The worker side's RQ functions, by import path.
RUN_CHUNK = "services.synth.chunks.run_chunk"
ON_CHUNK_FAILURE = "services.synth.chunks.on_chunk_failure"


class UnknownJobError(PoseError):
    """No job with this id (never submitted, or expired)."""


class JobConflictError(PoseError):
    """The request conflicts with the state of a job or an output folder."""


def job_key(job_id: str) -> str:
    return f"synth:job:{job_id}"


def done_key(job_id: str) -> str:
    return f"synth:job:{job_id}:done"


def errors_key(job_id: str) -> str:
    return f"synth:job:{job_id}:errors"


def output_key(output_folder: str) -> str:
    return f"synth:output:{output_folder}"


def chunk_job_id(job_id: str, chunk: int) -> str:
    """The RQ job id of one chunk (deterministic, so chunks can be found and dropped)."""
    return f"synth-{job_id}-{chunk:05d}"


# --- state transitions (atomic in Redis) -------------------------------------------------------

# KEYS[1] job hash. ARGV: to-state, n, n allowed from-states, then field/value pairs to set.
# Returns the state after the call (nil when the job does not exist).
_TRANSITION = """
local state = redis.call('HGET', KEYS[1], 'state')
if not state then return nil end
local n = tonumber(ARGV[2])
for i = 3, 2 + n do
  if state == ARGV[i] then
    redis.call('HSET', KEYS[1], 'state', ARGV[1])
    for j = 3 + n, #ARGV, 2 do redis.call('HSET', KEYS[1], ARGV[j], ARGV[j + 1]) end
    return ARGV[1]
  end
end
return state
"""

# KEYS[1] job hash, KEYS[2] done set. ARGV: chunk, images, seconds, ttl.
# Counts a chunk only the first time it is added. Returns the number of done chunks.
_CHUNK_DONE = """
if redis.call('EXISTS', KEYS[1]) == 0 then return -1 end
if redis.call('SADD', KEYS[2], ARGV[1]) == 1 then
  redis.call('HINCRBY', KEYS[1], 'done_images', ARGV[2])
  redis.call('HINCRBYFLOAT', KEYS[1], 'chunk_s', ARGV[3])
end
redis.call('EXPIRE', KEYS[1], ARGV[4])
redis.call('EXPIRE', KEYS[2], ARGV[4])
return redis.call('SCARD', KEYS[2])
"""


def transition(conn: redis.Redis, job_id: str, to: JobState, from_states: tuple[JobState, ...],
               **fields: str | float) -> JobState | None:
    """Move a job to ``to`` if its state is one of ``from_states``, setting ``fields`` too.

    Returns the state after the call (unchanged if the move was not allowed),
    or None when the job does not exist.
    """
    args = [to.value, len(from_states), *(s.value for s in from_states)]
    for k, v in fields.items():
        args += [k, str(v)]
    state = conn.eval(_TRANSITION, 1, job_key(job_id), *args)
    return None if state is None else JobState(state.decode() if isinstance(state, bytes) else state)


def record_error(conn: redis.Redis, job_id: str, chunk: int, message: str, attempts_left: int,
                 ttl_s: int) -> None:
    """Append a chunk error to the job's status (the latest MAX_ERRORS_KEPT are kept)."""
    entry = ChunkError(chunk=chunk, message=message, attempts_left=attempts_left, at=time.time())
    with conn.pipeline() as pipe:
        pipe.rpush(errors_key(job_id), entry.model_dump_json())
        pipe.ltrim(errors_key(job_id), -MAX_ERRORS_KEPT, -1)
        pipe.expire(errors_key(job_id), ttl_s)
        pipe.execute()


def mark_chunk_done(conn: redis.Redis, job_id: str, chunk: int, images: int, seconds: float, ttl_s: int) -> int:
    """Add ``chunk`` to the job's done set, counting its images and time the first time only.

    Returns the number of done chunks, or -1 when the job record is gone.
    """
    return int(conn.eval(_CHUNK_DONE, 2, job_key(job_id), done_key(job_id), chunk, images, seconds, ttl_s))


# --- paths --------------------------------------------------------------------------------------

def resolve_spec_paths(spec: SynthesisSpec, settings: Settings, check_exists: bool = True
                       ) -> tuple[list[tuple[str, Path]], list[tuple[str, Path]], Path]:
    """Resolve a spec's sources under data_root and its output under output_root.

    Returns (mocap sources, image sources, output folder) as (format, path)
    lists in spec order. Raises PathOutsideRootError for a path that leads
    out of its root and, with ``check_exists``, DataSourceError for a source
    that does not exist (the message names the path as the spec gave it).
    """
    def resolve(sources) -> list[tuple[str, Path]]:
        out = []
        for src in sources:
            path = resolve_under(settings.data_root, src.path)
            if check_exists and not path.exists():
                raise DataSourceError(src.path, f"{src.format} source not found under the data root")
            out.append((src.format, path))
        return out

    output = resolve_under(settings.output_root, spec.output, allow_root=False)
    return resolve(spec.mocap_sources), resolve(spec.image_sources), output


# --- submission, status, listing, cancellation ---------------------------------------------------

def check_limits(spec: SynthesisSpec, settings: Settings) -> None:
    """Refuse specs over the configured maxima (InvalidInputError with the field name)."""
    if spec.num_poses > settings.max_poses:
        raise InvalidInputError(f"num_poses {spec.num_poses} is over the maximum of {settings.max_poses} "
                                "(SYNTH_MAX_POSES)", field="num_poses")
    if spec.shard_size > settings.max_shard_size:
        raise InvalidInputError(f"shard_size {spec.shard_size} is over the maximum of "
                                f"{settings.max_shard_size} (SYNTH_MAX_SHARD_SIZE)", field="shard_size")
    if spec.num_chunks > settings.max_chunks:
        raise InvalidInputError(f"the job would have {spec.num_chunks} shards, over the maximum of "
                                f"{settings.max_chunks} (SYNTH_MAX_CHUNKS): raise shard_size",
                                field="shard_size")


def submit_job(conn: redis.Redis, settings: Settings, spec: SynthesisSpec) -> str:
    """Validate a spec against the roots and limits, record the job and enqueue its chunks.

    The job hash, its place in the recent list and every chunk are written in
    one MULTI/EXEC transaction: either the job is accepted with all its
    chunks in Redis, or (Redis down) nothing is and redis.ConnectionError
    propagates. Returns the new job id.

    Raises InvalidInputError (PathOutsideRootError, limits), DataSourceError
    (missing source) and JobConflictError (output folder not empty or owned
    by another job).
    """
    check_limits(spec, settings)
    _, _, output = resolve_spec_paths(spec, settings)
    if output.exists() and (not output.is_dir() or any(output.iterdir())):
        raise JobConflictError(f"output {spec.output!r} already exists and is not an empty folder; "
                               "choose another output name", output=spec.output)
    job_id = uuid.uuid4().hex
    claim = output_key(str(output))
    if not conn.set(claim, job_id, nx=True, ex=settings.job_ttl_s):
        owner = conn.get(claim)
        raise JobConflictError(f"output {spec.output!r} belongs to job {owner.decode() if owner else '?'}",
                               output=spec.output)
    now = time.time()
    queue = Queue(settings.queue, connection=conn)
    chunks = [
        Queue.prepare_data(
            RUN_CHUNK, (job_id, c), job_id=chunk_job_id(job_id, c),
            description=f"synth {job_id} chunk {c}/{spec.num_chunks}",
            timeout=settings.chunk_timeout_s,
            retry=Retry(max=settings.chunk_retries) if settings.chunk_retries else None,
            on_failure=Callback(ON_CHUNK_FAILURE),
            result_ttl=settings.job_ttl_s, failure_ttl=settings.job_ttl_s,
        )
        for c in range(spec.num_chunks)
    ]
    try:
        with conn.pipeline(transaction=True) as pipe:
            pipe.hset(job_key(job_id), mapping={
                "spec": spec.model_dump_json(), "state": JobState.queued.value,
                "total": spec.total_images, "num_chunks": spec.num_chunks,
                "done_images": 0, "chunk_s": 0.0, "created_at": now,
            })
            pipe.expire(job_key(job_id), settings.job_ttl_s)
            pipe.zadd(JOBS_KEY, {job_id: now})
            queue.enqueue_many(chunks, pipeline=pipe)
            pipe.execute()
    except Exception:
        try:
            conn.delete(claim)
        except redis.RedisError:
            pass  # the claim expires with the job TTL
        raise
    log.info("job %s: %d images in %d chunks -> %s", job_id, spec.total_images, spec.num_chunks, spec.output)
    return job_id


def _text(v: bytes | None) -> str | None:
    return None if v is None else v.decode()


def _float(v: bytes | None) -> float | None:
    return None if v in (None, b"") else float(v)


def get_status(conn: redis.Redis, job_id: str) -> JobStatus:
    """The job's state, progress, shards so far, errors and timings (UnknownJobError if absent)."""
    with conn.pipeline(transaction=True) as pipe:
        pipe.hgetall(job_key(job_id))
        pipe.smembers(done_key(job_id))
        pipe.lrange(errors_key(job_id), 0, -1)
        h, done, errors = pipe.execute()
    if not h:
        raise UnknownJobError(f"no synthesis job {job_id!r}", job_id=job_id)
    state = JobState(h[b"state"].decode())
    spec = SynthesisSpec.model_validate_json(h[b"spec"])
    done_chunks = sorted(int(c) for c in done)
    started, ended = _float(h.get(b"started_at")), _float(h.get(b"ended_at"))
    elapsed = None if started is None else (ended or time.time()) - started
    return JobStatus(
        job_id=job_id, state=state, spec=spec,
        progress=Progress(done=int(h[b"done_images"]), total=int(h[b"total"]),
                          chunks_done=len(done_chunks), chunks_total=int(h[b"num_chunks"])),
        shards=[shard_name(c) for c in done_chunks],
        errors=[ChunkError.model_validate_json(e) for e in errors],
        failure=_text(h.get(b"failure")), manifest=_text(h.get(b"manifest")),
        timings=Timings(created_at=float(h[b"created_at"]), started_at=started, ended_at=ended,
                        elapsed_s=elapsed, chunk_s=float(h[b"chunk_s"])),
    )


def list_jobs(conn: redis.Redis, settings: Settings) -> list[JobStatus]:
    """The most recent jobs, newest first; ids whose records expired are dropped from the list."""
    conn.zremrangebyscore(JOBS_KEY, 0, time.time() - settings.job_ttl_s)
    out = []
    for raw in conn.zrevrange(JOBS_KEY, 0, settings.recent_jobs - 1):
        try:
            out.append(get_status(conn, raw.decode()))
        except UnknownJobError:
            conn.zrem(JOBS_KEY, raw)
    return out


def cancel_job(conn: redis.Redis, settings: Settings, job_id: str) -> JobStatus:
    """Cancel a queued or running job: queued chunks are dropped, running ones finish their shard.

    Cancelling a cancelled job is a no-op; a finished or failed job raises
    JobConflictError, an unknown one UnknownJobError.
    """
    state = transition(conn, job_id, JobState.cancelled, (JobState.queued, JobState.running),
                       ended_at=time.time())
    if state is None:
        raise UnknownJobError(f"no synthesis job {job_id!r}", job_id=job_id)
    if state is not JobState.cancelled:
        raise JobConflictError(f"job {job_id} is already {state.value}", job_id=job_id, state=state.value)
    drop_queued_chunks(conn, job_id)
    return get_status(conn, job_id)


def drop_queued_chunks(conn: redis.Redis, job_id: str) -> int:
    """Cancel the job's chunks that RQ has not started yet. Returns how many were dropped.

    A chunk that starts anyway (a race with a worker) sees the job's terminal
    state and returns without writing.
    """
    num_chunks = int(conn.hget(job_key(job_id), "num_chunks") or 0)
    ids = [chunk_job_id(job_id, c) for c in range(num_chunks)]
    dropped = 0
    for job in Job.fetch_many(ids, connection=conn):
        if job is not None and job.get_status(refresh=False) in (RqStatus.QUEUED, RqStatus.SCHEDULED,
                                                                 RqStatus.DEFERRED):
            try:
                job.cancel()
                dropped += 1
            except InvalidJobOperation:
                pass
    return dropped
