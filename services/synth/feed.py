"""Chunk feeding: a job's chunks reach the RQ queue a window at a time, never all at once.

A job of N chunks has at most ``SYNTH_ENQUEUE_WINDOW`` chunks in RQ that are
not finished yet. Its cursor ``synth:job:{id}:next`` is the number of chunks
enqueued so far; ``feed`` moves it forward to ``finished + window`` (at most
N), enqueuing the chunks in between and moving the cursor in one MULTI/EXEC
under WATCH of the cursor, so that two feeders never enqueue a chunk twice and
a feeder that dies mid-way enqueues nothing. Submission and cancellation
therefore cost the same at any allowed size: O(window) Redis commands.

``feed`` is called by the API right after a submission, by a worker after each
chunk it finishes, and by every worker's maintenance for each job in
``synth:feeding`` (jobs whose cursor has not reached N), so that a job whose
first feed was lost (a Redis fault just after the submission) is fed later.
"""

from __future__ import annotations

import logging

import redis
from rq import Callback, Queue, Retry
from rq.job import Job
from rq.job import JobStatus as RqStatus

from services.synth.config import Settings
from services.synth.schemas import JobState

log = logging.getLogger(__name__)

FEEDING_KEY = "synth:feeding"
#: The worker side's RQ functions, by import path.
RUN_CHUNK = "services.synth.chunks.run_chunk"
ON_CHUNK_FAILURE = "services.synth.chunks.on_chunk_failure"
#: How long RQ keeps a finished chunk's own record (the job hash keeps the progress).
CHUNK_RESULT_TTL_S = 600
TERMINAL = {s.value for s in JobState if s.is_terminal}


def job_key(job_id: str) -> str:
    return f"synth:job:{job_id}"


def done_key(job_id: str) -> str:
    """The bitmap of finished chunks: bit c is 1 once chunk c is done."""
    return f"synth:job:{job_id}:done"


def cursor_key(job_id: str) -> str:
    return f"synth:job:{job_id}:next"


def chunk_job_id(job_id: str, chunk: int) -> str:
    """The RQ job id of one chunk (deterministic, so chunks can be found and dropped)."""
    return f"synth-{job_id}-{chunk:05d}"


def _chunk_data(settings: Settings, job_id: str, chunk: int, num_chunks: int):
    return Queue.prepare_data(
        RUN_CHUNK, (job_id, chunk), job_id=chunk_job_id(job_id, chunk),
        description=f"synth {job_id} chunk {chunk}/{num_chunks}",
        timeout=settings.chunk_timeout_s,
        retry=Retry(max=settings.chunk_retries) if settings.chunk_retries else None,
        on_failure=Callback(ON_CHUNK_FAILURE),
        result_ttl=min(CHUNK_RESULT_TTL_S, settings.job_ttl_s), failure_ttl=settings.job_ttl_s,
    )


def feed(conn: redis.Redis, settings: Settings, job_id: str) -> int:
    """Enqueue the job's next chunks, up to ``enqueue_window`` unfinished ones. Returns how many.

    A terminal, finished or vanished job leaves ``synth:feeding``.
    """
    queue = Queue(settings.queue, connection=conn)
    with conn.pipeline(transaction=True) as pipe:
        while True:
            try:
                pipe.watch(cursor_key(job_id))
                cursor = pipe.get(cursor_key(job_id))
                state, num_chunks = pipe.hmget(job_key(job_id), "state", "num_chunks")
                if cursor is None or state is None or state.decode() in TERMINAL \
                        or int(cursor) >= int(num_chunks):
                    pipe.multi()
                    pipe.srem(FEEDING_KEY, job_id)
                    pipe.execute()
                    return 0
                start, num_chunks = int(cursor), int(num_chunks)
                stop = min(num_chunks, pipe.bitcount(done_key(job_id)) + settings.enqueue_window)
                if stop <= start:
                    pipe.unwatch()
                    return 0
                pipe.multi()
                queue.enqueue_many([_chunk_data(settings, job_id, c, num_chunks) for c in range(start, stop)],
                                   pipeline=pipe)
                pipe.set(cursor_key(job_id), stop, keepttl=True)
                if stop == num_chunks:
                    pipe.srem(FEEDING_KEY, job_id)
                pipe.execute()
                return stop - start
            except redis.WatchError:
                continue


def feed_all(conn: redis.Redis, settings: Settings) -> int:
    """Feed every job in ``synth:feeding`` (a worker's maintenance). Returns the chunks enqueued."""
    return sum(feed(conn, settings, raw.decode()) for raw in conn.smembers(FEEDING_KEY))


def stop_feeding(conn: redis.Redis, job_id: str, num_chunks: int) -> int:
    """Move the cursor to the end (no more chunks are enqueued); returns the old cursor.

    Setting the cursor also aborts a concurrent ``feed`` (it WATCHes it), which
    then sees the job's terminal state and enqueues nothing.
    """
    with conn.pipeline(transaction=True) as pipe:
        pipe.set(cursor_key(job_id), num_chunks, keepttl=True, get=True)
        pipe.srem(FEEDING_KEY, job_id)
        old, _ = pipe.execute()
    return num_chunks if old is None else int(old)


def drop_queued_chunks(conn: redis.Redis, job_id: str) -> int:
    """Stop feeding the job and delete its chunks that RQ has not started. Returns how many.

    Only the enqueued, unfinished chunks are looked at (at most about a window).
    A chunk that starts anyway (a race with a worker) sees the job's terminal
    state and returns without writing.
    """
    num_chunks = int(conn.hget(job_key(job_id), "num_chunks") or 0)
    enqueued = stop_feeding(conn, job_id, num_chunks)
    done = conn.get(done_key(job_id)) or b""
    ids = [chunk_job_id(job_id, c) for c in range(enqueued) if not _bit(done, c)]
    dropped = 0
    with conn.pipeline(transaction=False) as pipe:
        for job in Job.fetch_many(ids, connection=conn):
            if job is not None and job.get_status(refresh=False) in (RqStatus.QUEUED, RqStatus.SCHEDULED,
                                                                     RqStatus.DEFERRED):
                job.delete(pipeline=pipe)
                dropped += 1
        pipe.execute()
    return dropped


def _bit(bitmap: bytes, i: int) -> bool:
    """Bit ``i`` of a Redis bitmap (bit 0 is the high bit of byte 0)."""
    return i // 8 < len(bitmap) and bool(bitmap[i // 8] & (0x80 >> (i % 8)))


def done_chunks(bitmap: bytes) -> list[int]:
    """The indices of the set bits of a Redis bitmap, ascending."""
    return [i for i in range(8 * len(bitmap)) if _bit(bitmap, i)]
