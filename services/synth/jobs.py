"""Synthesis jobs, the API side: submission, status, listing, cancellation, job state in Redis.

The worker side (the RQ chunk function, its failure callback and the input
cache) is ``services.synth.chunks``. The API side names it by import path
only (``services.synth.feed``), so the API never imports the synthesis engine
(or its numba kernels).

A job of ``total = num_poses * views_per_pose`` images is split into chunks
of one shard each, fed to the ``synth`` RQ queue a window at a time
(``services.synth.feed``). Chunk ``c`` covers the
image numbers ``[c * shard_size, min((c + 1) * shard_size, total))`` and
writes ``<output>/shard-{c:05d}.tar`` through ShardWriter (temporary name,
atomic rename). Samples depend only on (seed, image number), and the tar bytes
only on the samples, so running a chunk twice rewrites a byte-identical shard.

Job state lives in Redis, next to RQ's own keys:

- ``synth:job:{id}``: a hash (spec, state, counts, timings, failure, manifest);
- ``synth:job:{id}:done``: a bitmap of the finished chunks (one bit each).
  Progress is counted when a chunk's bit is first set, in one Lua script, so
  a chunk that is retried or runs twice never counts twice;
- ``synth:job:{id}:next``: how many chunks are enqueued so far (``feed``);
- ``synth:job:{id}:errors``: the latest chunk errors (JSON, capped);
- ``synth:jobs``: a sorted set of job ids by creation time;
- ``synth:output:{resolved output folder}``: which job owns an output folder;
- ``synth:feeding``: the jobs whose chunks are not all enqueued yet.

A submission writes the claim of the output folder, the job hash, its place in
the recent list and the cursor in one Lua script, which does nothing when Redis
runs it later than a deadline shortly after the API read Redis's clock: a
submission that times out (Redis stalled) leaves neither a job nor a claim
behind its 503, even when Redis resumes and runs the buffered script.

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
import shutil
import time
import uuid
from pathlib import Path

import redis

from services.synth.config import Settings
from services.synth.feed import FEEDING_KEY, chunk_job_id, cursor_key, done_chunks, done_key, drop_queued_chunks, \
    feed, job_key
from services.synth.schemas import ChunkError, JobState, JobStatus, Progress, SynthesisSpec, Timings
from shared.errors import DataSourceError, InvalidInputError, PoseError
from shared.paths import resolve_under
from shared.shards import shard_name

log = logging.getLogger(__name__)

__all__ = ["JOBS_KEY", "JobConflictError", "UnknownJobError", "cancel_job", "check_limits", "chunk_job_id",
           "done_key", "drop_queued_chunks", "get_status", "job_key", "list_jobs", "mark_chunk_done",
           "record_error", "resolve_spec_paths", "submit_job", "transition"]

JOBS_KEY = "synth:jobs"
MAX_ERRORS_KEPT = 50


class UnknownJobError(PoseError):
    """No job with this id (never submitted, or expired)."""


class JobConflictError(PoseError):
    """The request conflicts with the state of a job or an output folder."""


def errors_key(job_id: str) -> str:
    return f"synth:job:{job_id}:errors"


def output_key(output_folder: str) -> str:
    return f"synth:output:{output_folder}"


# --- state transitions (atomic in Redis) -------------------------------------------------------

# KEYS[1] job hash. ARGV: to-state, n, n allowed from-states, then field/value pairs to set.
# Returns {state after the call, 1 if this call moved it else 0} (nil when the job does not exist).
_TRANSITION = """
local state = redis.call('HGET', KEYS[1], 'state')
if not state then return nil end
local n = tonumber(ARGV[2])
for i = 3, 2 + n do
  if state == ARGV[i] then
    redis.call('HSET', KEYS[1], 'state', ARGV[1])
    for j = 3 + n, #ARGV, 2 do redis.call('HSET', KEYS[1], ARGV[j], ARGV[j + 1]) end
    return {ARGV[1], 1}
  end
end
return {state, 0}
"""

# KEYS[1] job hash, KEYS[2] done bitmap. ARGV: chunk, images, seconds, ttl.
# Counts a chunk only the first time its bit is set. Returns the number of done chunks.
_CHUNK_DONE = """
if redis.call('EXISTS', KEYS[1]) == 0 then return -1 end
if redis.call('SETBIT', KEYS[2], ARGV[1], 1) == 0 then
  redis.call('HINCRBY', KEYS[1], 'done_images', ARGV[2])
  redis.call('HINCRBYFLOAT', KEYS[1], 'chunk_s', ARGV[3])
end
redis.call('EXPIRE', KEYS[1], ARGV[4])
redis.call('EXPIRE', KEYS[2], ARGV[4])
return redis.call('BITCOUNT', KEYS[2])
"""

# KEYS: claim, job hash, recent list, cursor, feeding set. ARGV: job id, deadline (ms, Redis clock),
# ttl, now, spec, total, num_chunks. Claims the output and creates the job, or does nothing.
_SUBMIT = """
redis.replicate_commands()  -- Redis 5 and 6: writes after TIME (a no-op from Redis 7)
local t = redis.call('TIME')
if tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000) > tonumber(ARGV[2]) then return {'late'} end
local owner = redis.call('GET', KEYS[1])
if owner then
  if owner == ARGV[1] then return {'ok'} end
  return {'taken', owner}
end
redis.call('SET', KEYS[1], ARGV[1], 'EX', ARGV[3])
redis.call('HSET', KEYS[2], 'spec', ARGV[5], 'state', 'queued', 'total', ARGV[6], 'num_chunks', ARGV[7],
           'done_images', 0, 'chunk_s', 0, 'created_at', ARGV[4])
redis.call('EXPIRE', KEYS[2], ARGV[3])
redis.call('ZADD', KEYS[3], ARGV[4], ARGV[1])
redis.call('SET', KEYS[4], 0, 'EX', ARGV[3])
redis.call('SADD', KEYS[5], ARGV[1])
return {'ok'}
"""


def _move(conn: redis.Redis, job_id: str, to: JobState, from_states: tuple[JobState, ...],
          **fields: str | float) -> tuple[JobState, bool] | None:
    args = [to.value, len(from_states), *(s.value for s in from_states)]
    for k, v in fields.items():
        args += [k, str(v)]
    out = conn.eval(_TRANSITION, 1, job_key(job_id), *args)
    if out is None:
        return None
    state = out[0].decode() if isinstance(out[0], bytes) else out[0]
    return JobState(state), bool(int(out[1]))


def transition(conn: redis.Redis, job_id: str, to: JobState, from_states: tuple[JobState, ...],
               **fields: str | float) -> JobState | None:
    """Move a job to ``to`` if its state is one of ``from_states``, setting ``fields`` too.

    Returns the state after the call (unchanged if the move was not allowed),
    or None when the job does not exist.
    """
    out = _move(conn, job_id, to, from_states, **fields)
    return None if out is None else out[0]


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
    """Set ``chunk``'s bit in the job's done bitmap, counting its images and time the first time only.

    Returns the number of done chunks, or -1 when the job record is gone.
    """
    return int(conn.eval(_CHUNK_DONE, 2, job_key(job_id), done_key(job_id), chunk, images, seconds, ttl_s))


#: What each source format is on disk (the loaders' rules, checked at submission).
SOURCE_SHAPES = {
    "bvh": "a .bvh file, or a folder holding .bvh files",
    "h36m": "an .npz file, or a folder holding .npz files",
    "lsp": "a folder holding joints.mat",
    "coco": "a .json file",
    "mpii": "a .json file",
}


def _has_format(fmt: str, path: Path) -> bool:
    """Whether ``path`` has the shape of a ``fmt`` source (SOURCE_SHAPES); its contents are the worker's."""
    if fmt == "lsp":
        return (path / "joints.mat").is_file()
    if fmt in ("coco", "mpii"):
        return path.is_file() and path.suffix.lower() == ".json"
    suffix = ".bvh" if fmt == "bvh" else ".npz"
    if path.is_file():
        return path.suffix.lower() == suffix
    return path.is_dir() and next(path.rglob(f"*{suffix}"), None) is not None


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
            if check_exists and not _has_format(src.format, path):
                raise DataSourceError(src.path, f"is not a {src.format} source: {SOURCE_SHAPES[src.format]}")
            out.append((src.format, path))
        return out

    output = resolve_under(settings.output_root, spec.output, allow_root=False)
    return resolve(spec.mocap_sources), resolve(spec.image_sources), output


# --- submission, status, listing, cancellation ---------------------------------------------------

def check_limits(spec: SynthesisSpec, settings: Settings) -> None:
    """Refuse specs over the configured maxima (InvalidInputError naming the limit and its value)."""
    def refuse(what: str, value: int, limit: int, setting: str, field: str, hint: str = "") -> None:
        raise InvalidInputError(f"{what} {value} is over the maximum of {limit} (SYNTH_{setting.upper()}){hint}",
                                field=field, limit=setting, maximum=limit, value=value)

    if spec.num_poses > settings.max_poses:
        refuse("num_poses", spec.num_poses, settings.max_poses, "max_poses", "num_poses")
    if spec.shard_size > settings.max_shard_size:
        refuse("shard_size", spec.shard_size, settings.max_shard_size, "max_shard_size", "shard_size")
    if spec.total_images > settings.max_total_images:
        refuse("the job's image count (num_poses x views_per_pose)", spec.total_images,
               settings.max_total_images, "max_total_images", "num_poses")
    if spec.num_chunks > settings.max_chunks:
        refuse("the job's shard count", spec.num_chunks, settings.max_chunks, "max_chunks", "shard_size",
               ": raise shard_size")


def check_free_space(spec: SynthesisSpec, settings: Settings, output: Path) -> None:
    """Refuse a job whose estimated output (total x SYNTH_BYTES_PER_IMAGE) exceeds the free space."""
    folder = output
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    free = shutil.disk_usage(folder).free
    need = spec.total_images * settings.bytes_per_image
    if need > free:
        raise InvalidInputError(
            f"the job's output, about {need} bytes ({spec.total_images} images x {settings.bytes_per_image} "
            f"bytes, SYNTH_BYTES_PER_IMAGE), is over the {free} bytes free under the output root",
            field="num_poses", limit="free_space", maximum=free, value=need)


def submit_job(conn: redis.Redis, settings: Settings, spec: SynthesisSpec) -> str:
    """Validate a spec against the roots, limits and free space, record the job, feed its first chunks.

    The output claim and the job record are created together by one Lua
    script, or not at all (``_SUBMIT``: nothing when Redis runs it after the
    deadline). Redis errors propagate (503) with nothing changed. Once the job
    exists, its first window of chunks is enqueued (``feed``); when that fails,
    the job stays accepted and a worker's maintenance feeds it. Returns the id.

    Raises InvalidInputError (PathOutsideRootError, limits), DataSourceError
    (missing source) and JobConflictError (output folder not empty or owned
    by another job).
    """
    check_limits(spec, settings)
    _, _, output = resolve_spec_paths(spec, settings)
    if output.exists() and (not output.is_dir() or any(output.iterdir())):
        raise JobConflictError(f"output {spec.output!r} already exists and is not an empty folder; "
                               "choose another output name", output=spec.output)
    check_free_space(spec, settings, output)
    job_id = uuid.uuid4().hex
    seconds, micros = conn.time()
    deadline_ms = seconds * 1000 + micros // 1000 + round(1000 * settings.submit_deadline_s)
    keys = [output_key(str(output)), job_key(job_id), JOBS_KEY, cursor_key(job_id), FEEDING_KEY]
    out = conn.eval(_SUBMIT, len(keys), *keys, job_id, deadline_ms, settings.job_ttl_s, time.time(),
                    spec.model_dump_json(), spec.total_images, spec.num_chunks)
    verdict = out[0].decode()
    if verdict == "late":
        raise redis.TimeoutError("Redis answered the submission after its deadline; nothing was changed")
    if verdict == "taken":
        raise JobConflictError(f"output {spec.output!r} belongs to job {out[1].decode()}", output=spec.output)
    try:
        feed(conn, settings, job_id)
    except redis.RedisError as e:
        log.warning("job %s: first chunks not enqueued (%s); a worker will feed them", job_id, e)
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
        pipe.get(done_key(job_id))
        pipe.lrange(errors_key(job_id), 0, -1)
        h, done, errors = pipe.execute()
    if not h:
        raise UnknownJobError(f"no synthesis job {job_id!r}", job_id=job_id)
    state = JobState(h[b"state"].decode())
    spec = SynthesisSpec.model_validate_json(h[b"spec"])
    finished = done_chunks(done or b"")
    started, ended = _float(h.get(b"started_at")), _float(h.get(b"ended_at"))
    elapsed = None if started is None else (ended or time.time()) - started
    return JobStatus(
        job_id=job_id, state=state, spec=spec,
        progress=Progress(done=int(h[b"done_images"]), total=int(h[b"total"]),
                          chunks_done=len(finished), chunks_total=int(h[b"num_chunks"])),
        shards=[shard_name(c) for c in finished],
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


def cancel_job(conn: redis.Redis, settings: Settings, job_id: str) -> tuple[JobStatus, bool]:
    """Cancel a queued or running job: queued chunks are dropped, running ones finish their shard.

    Returns the status and whether this call cancelled the job: cancelling a
    cancelled job is a no-op (False). A finished or failed job raises
    JobConflictError, an unknown one UnknownJobError.
    """
    out = _move(conn, job_id, JobState.cancelled, (JobState.queued, JobState.running), ended_at=time.time())
    if out is None:
        raise UnknownJobError(f"no synthesis job {job_id!r}", job_id=job_id)
    state, moved = out
    if state is not JobState.cancelled:
        raise JobConflictError(f"job {job_id} is already {state.value}", job_id=job_id, state=state.value)
    if moved:
        drop_queued_chunks(conn, job_id)
    return get_status(conn, job_id), moved
