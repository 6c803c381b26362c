"""``python -m services.synth.worker``: one RQ worker on the ``synth`` queue.

The worker runs chunks in its own process (a SimpleWorker, no fork per job),
so the pose library and the matcher-ready 2D pool that a chunk loads stay in
``chunks.INPUTS`` and later chunks of the same source set reuse them; loading
and indexing the pool is the slow part, and it happens once per worker and
source set, not once per chunk.

Running in-process loses the forking worker's supervision, so these are
added back:

- a heartbeat thread refreshes the chunk's lease in RQ's StartedJobRegistry
  every ``SYNTH_HEARTBEAT_S`` seconds while the chunk runs; the lease is three
  heartbeats long. A worker that dies (SIGKILL, lost host) stops refreshing,
  and its chunk counts as abandoned soon after, instead of after RQ's
  default of the job timeout plus a minute;
- a lease is judged by its own heartbeat only: RQ's StartedJobRegistry
  cleanup, which the periodic maintenance runs (one worker at a time, under
  RQ's lock), retries each chunk whose lease has run out
  (``Retry(max=SYNTH_CHUNK_RETRIES)``) or fails it. Worker records (hostname,
  pid) are never taken as evidence of death: Redis may lose them (a restart
  without persistence) while the worker lives, and a restarted container may
  reuse its predecessor's hostname and pid. A killed worker's chunk is
  therefore run again within one lease plus one maintenance interval of the
  kill (``SYNTH_HEARTBEAT_S`` x 3 + ``SYNTH_MAINTENANCE_S``), by whichever
  worker runs the maintenance first, a restarted one included;
- the maintenance also feeds every job whose chunks are not all enqueued yet
  (``services.synth.feed``), in case the feed after its submission was lost.

A chunk that raises is recorded in the job status by the failure callback
and retried by RQ; the worker itself carries on with the next chunk.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from pathlib import Path

import redis
from rq import Queue, SimpleWorker
from rq.job import Job

from services.synth import chunks, feed
from services.synth.config import Settings, get_settings

log = logging.getLogger(__name__)


class SynthWorker(SimpleWorker):
    """A SimpleWorker with a lease heartbeat and recovery of dead workers' chunks.

    heartbeat_s: seconds between lease refreshes while a chunk runs.
    lease_s: how long a lease lasts without a refresh.
    """

    def __init__(self, *args, heartbeat_s: float, lease_s: int, alive_file: Path | None = None,
                 **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.heartbeat_s = heartbeat_s
        self.lease_s = lease_s
        self.alive_file = alive_file

    def heartbeat(self, timeout: int | None = None, pipeline=None) -> None:
        # RQ's own worker heartbeat (idle: every dequeue timeout; busy: every job check);
        # the alive file's age is what the container healthcheck reads.
        super().heartbeat(timeout, pipeline)
        if self.alive_file is not None:
            self.alive_file.touch()

    def get_heartbeat_ttl(self, job: Job, working_time: float = 0.0) -> int:
        # The lease of a running chunk; the heartbeat thread keeps it fresh.
        return self.lease_s

    def execute_job(self, job: Job, queue: Queue) -> None:
        stop = threading.Event()
        beat = threading.Thread(target=self._beat_while_running, args=(job, stop),
                                name="synth-lease", daemon=True)
        beat.start()
        try:
            super().execute_job(job, queue)
        finally:
            stop.set()
            beat.join()

    def _beat_while_running(self, job: Job, stop: threading.Event) -> None:
        while not stop.wait(self.heartbeat_s):
            execution = next(iter(list(self.executions.values())), None)
            if execution is None:
                continue
            try:
                self.maintain_heartbeats(job, execution)
            except redis.RedisError as e:
                log.warning("worker %s: lease heartbeat failed: %s", self.name, e)

    def subscribe(self) -> None:
        # As rq's, but the command thread wakes every second instead of every
        # 60: a worker that stops right after starting (burst mode on an empty
        # queue) otherwise waits up to a minute to close the channel.
        self.pubsub = self.connection.pubsub()
        self.pubsub.subscribe(**{self.pubsub_channel_name: self.handle_payload})
        self.pubsub_thread = self.pubsub.run_in_thread(sleep_time=1, daemon=True,
                                                       exception_handler=self._pubsub_exception_handler)

    def run_maintenance_tasks(self) -> None:
        try:
            feed.feed_all(self.connection, get_settings())
        except redis.RedisError as e:
            log.warning("worker %s: feeding jobs failed: %s", self.name, e)
        super().run_maintenance_tasks()


def build_worker(settings: Settings, connection: redis.Redis, name: str | None = None) -> SynthWorker:
    """A SynthWorker on ``settings.queue`` with the lease and maintenance timings of ``settings``."""
    chunks.INPUTS.maxsize = settings.cache_size
    return SynthWorker(
        [settings.queue], connection=connection, name=name,
        heartbeat_s=settings.heartbeat_s, lease_s=settings.lease_s, alive_file=settings.alive_file,
        job_monitoring_interval=max(1, round(settings.heartbeat_s)),
        maintenance_interval=settings.maintenance_s,
        # An idle worker wakes from its blocking dequeue every worker_ttl - 15 s
        # and runs the maintenance when it is due.
        worker_ttl=settings.maintenance_s + 15,
    )


def wait_for_redis(connection: redis.Redis, timeout_s: float = 30.0) -> None:
    """Block until Redis answers PING (raises redis.ConnectionError after timeout_s)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            connection.ping()
            return
        except redis.ConnectionError:
            if time.monotonic() > deadline:
                raise
            log.warning("waiting for Redis ...")
            time.sleep(1.0)


def check_alive(settings: Settings) -> int:
    """Exit status of the healthcheck: 0 when SYNTH_ALIVE_FILE was touched within ``alive_s``."""
    if settings.alive_file is None:
        print("SYNTH_ALIVE_FILE is not set")
        return 1
    try:
        age = time.time() - settings.alive_file.stat().st_mtime
    except OSError as e:
        print(f"no heartbeat yet: {e.strerror}")
        return 1
    print(f"last heartbeat {age:.0f} s ago (at most {settings.alive_s} s)")
    return 0 if age <= settings.alive_s else 1


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m services.synth.worker", description=__doc__.split("\n")[0])
    parser.add_argument("--burst", action="store_true", help="quit when the queue is empty")
    parser.add_argument("--check-alive", action="store_true",
                        help="exit 0 when this container's worker heartbeat is recent (the healthcheck)")
    parser.add_argument("--name", help="worker name (default: random)")
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    settings = get_settings()
    if args.check_alive:
        raise SystemExit(check_alive(settings))
    settings.output_root.mkdir(parents=True, exist_ok=True)
    connection = redis.Redis.from_url(settings.redis_url)
    wait_for_redis(connection)
    build_worker(settings, connection, args.name).work(burst=args.burst, logging_level=args.log_level)


if __name__ == "__main__":
    main()
