"""The synth worker: input cache, real worker processes, SIGKILL recovery, start-up checks."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading

from rq import Queue

from services.synth import chunks, jobs
from services.synth.schemas import JobState, SynthesisSpec
from shared.shards import TMP_MARK, iter_shard, list_shards
from tests.services.synth.support import fixture_spec, read_samples, start_worker, wait_for
from tests.support import REPO, stop_process


def submit(conn, settings, **overrides) -> str:
    return jobs.submit_job(conn, settings, SynthesisSpec(**fixture_spec(**overrides)))


def state_of(conn, job_id: str) -> JobState:
    return jobs.get_status(conn, job_id).state


def test_inputs_are_loaded_once_per_source_set(conn, settings, work):
    first = submit(conn, settings, output="a")
    second = submit(conn, settings, output="b", seed=3)
    work()
    assert state_of(conn, first) is state_of(conn, second) is JobState.finished
    assert chunks.INPUTS.loads == {"library": 1, "index": 1}  # 6 chunks, one load of each
    third = submit(conn, settings, output="c", max_images=4)  # another pool, the same library
    work()
    assert state_of(conn, third) is JobState.finished
    assert chunks.INPUTS.loads == {"library": 1, "index": 2}


def test_killed_worker_chunk_is_recovered_without_duplicates(conn, settings, synth_env, tmp_path):
    # Shards of 20 images take long enough that the kill lands inside one.
    job_id = submit(conn, settings, num_poses=6, views_per_pose=10, shard_size=20)
    out = settings.output_root / "run-a"
    damaged: list[str] = []
    done = threading.Event()

    def read_while_running():
        # A reader at any moment sees only complete shards under shard names.
        while not done.is_set():
            for path in list_shards(out) if out.is_dir() else []:
                try:
                    sum(1 for _ in iter_shard(path))
                except Exception as e:  # noqa: BLE001 - any failure to read is the finding
                    damaged.append(f"{path.name}: {e}")

    reader = threading.Thread(target=read_while_running, daemon=True)
    reader.start()
    first = start_worker(synth_env, tmp_path / "worker-1.log")
    second = None
    try:
        wait_for(lambda: out.is_dir() and any(TMP_MARK in p.name for p in out.iterdir()), 60,
                 "worker 1 to be writing a shard")
        first.send_signal(signal.SIGKILL)
        first.wait()
        assert state_of(conn, job_id) is JobState.running
        second = start_worker(synth_env, tmp_path / "worker-2.log")
        wait_for(lambda: state_of(conn, job_id).is_terminal, 90, "the job to end", interval_s=0.2)
        assert second.poll() is None
    finally:
        done.set()
        for proc in (first, second):
            if proc is not None:
                stop_process(proc)
        reader.join()
    status = jobs.get_status(conn, job_id)
    assert status.state is JobState.finished, (tmp_path / "worker-2.log").read_text()[-3000:]
    assert any("abandoned" in e.message for e in status.errors)
    assert damaged == []
    names = [p.name for p in list_shards(out)]
    assert names == status.shards == [f"shard-{c:05d}.tar" for c in range(3)]
    keys = [k for k, _, _ in read_samples(out, names)]
    assert len(keys) == len(set(keys)) == 60 == status.progress.done
    assert not [p for p in out.iterdir() if TMP_MARK in p.name]


def test_missing_source_fails_the_job_and_the_worker_carries_on(conn, settings, synth_env, tmp_path):
    shutil.copytree(settings.data_root / "lsp", settings.data_root / "lsp-copy")
    broken = submit(conn, settings, output="broken", image_sources=[{"format": "lsp", "path": "lsp-copy"}],
                    num_poses=1, views_per_pose=4)
    good = submit(conn, settings, output="good", num_poses=1, views_per_pose=4)
    # The source existed at submit time (the API checks); it disappears before the worker runs.
    shutil.rmtree(settings.data_root / "lsp-copy")
    proc = start_worker(synth_env, tmp_path / "worker.log")
    try:
        wait_for(lambda: state_of(conn, good).is_terminal, 60, "the good job to end", interval_s=0.2)
        assert proc.poll() is None
    finally:
        stop_process(proc)
    assert state_of(conn, good) is JobState.finished
    status = jobs.get_status(conn, broken)
    assert status.state is JobState.failed
    assert "lsp-copy" in status.failure and "not found" in status.failure


def test_cancel_lets_the_running_chunk_finish_its_shard(conn, settings, synth_env, tmp_path):
    job_id = submit(conn, settings, num_poses=4, views_per_pose=10, shard_size=10)
    out = settings.output_root / "run-a"
    proc = start_worker(synth_env, tmp_path / "worker.log")
    try:
        wait_for(lambda: out.is_dir() and any(TMP_MARK in p.name for p in out.iterdir()), 60,
                 "a chunk to be running")
        assert jobs.cancel_job(conn, settings, job_id)[0].state is JobState.cancelled
        wait_for(lambda: jobs.get_status(conn, job_id).shards, 60, "the running chunk's shard")
        wait_for(lambda: Queue(settings.queue, connection=conn).count == 0 and
                 not Queue(settings.queue, connection=conn).started_job_registry.get_job_ids(), 30,
                 "the worker to be idle")
    finally:
        stop_process(proc)
    status = jobs.get_status(conn, job_id)
    assert status.state is JobState.cancelled and status.manifest is None
    assert len(status.shards) == 1 and [p.name for p in list_shards(out)] == status.shards
    assert len(list(iter_shard(out / status.shards[0]))) == 10


def test_worker_without_roots_fails_at_start_up(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("SYNTH_")}
    r = subprocess.run([sys.executable, "-m", "services.synth.worker", "--burst"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    assert "data_root" in r.stderr and "output_root" in r.stderr


def test_nested_symlink_out_of_the_data_root_fails_the_job(conn, settings, work, tmp_path):
    outside = tmp_path / "outside"
    shutil.copytree(settings.data_root / "lsp" / "images", outside / "images")
    nested = settings.data_root / "nested_lsp"
    nested.mkdir()
    shutil.copy(settings.data_root / "lsp" / "joints.mat", nested / "joints.mat")
    os.symlink(outside / "images", nested / "images")
    job_id = submit(conn, settings, image_sources=[{"format": "lsp", "path": "nested_lsp"}])
    work()
    status = jobs.get_status(conn, job_id)
    assert status.state is JobState.failed and status.shards == []
    assert "nested_lsp/images" in status.failure and "outside the configured root" in status.failure
    assert str(tmp_path) not in status.failure and [e.attempts_left for e in status.errors] == [0]


def test_symlink_inside_the_data_root_keeps_working(conn, settings, work):
    inside = settings.data_root / "linked_lsp"
    inside.mkdir()
    shutil.copy(settings.data_root / "lsp" / "joints.mat", inside / "joints.mat")
    os.symlink(settings.data_root / "lsp" / "images", inside / "images")
    job_id = submit(conn, settings, image_sources=[{"format": "lsp", "path": "linked_lsp"}])
    work()
    assert state_of(conn, job_id) is JobState.finished


def test_alive_file_is_the_worker_healthcheck(synth_env, tmp_path):
    env = {**synth_env, "SYNTH_ALIVE_FILE": str(tmp_path / "worker.alive")}
    check = [sys.executable, "-m", "services.synth.worker", "--check-alive"]
    r = subprocess.run(check, cwd=REPO, env={**os.environ, **env}, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "no heartbeat yet" in r.stdout
    proc = start_worker(env, tmp_path / "worker.log")
    try:
        wait_for(lambda: (tmp_path / "worker.alive").exists(), 60, "the worker's first heartbeat")
        r = subprocess.run(check, cwd=REPO, env={**os.environ, **env}, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stdout
    finally:
        stop_process(proc)
    os.utime(tmp_path / "worker.alive", (0, 0))  # a heartbeat long ago: not alive
    r = subprocess.run(check, cwd=REPO, env={**os.environ, **env}, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
