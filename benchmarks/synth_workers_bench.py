"""Throughput of a real synthesis job with 1 and then 2 worker processes.

    python -m benchmarks.synth_workers_bench                 # 400 images, shards of 50
    python -m benchmarks.synth_workers_bench --images 800 --shard-size 100 --workers 1 2 4

For each worker count N: start N ``python -m services.synth.worker``
processes on a fresh queue, run a warm-up job (so every worker has compiled
its kernels and loaded the pool and library once, as a long-running worker
has), then time one job of --images images from submit until its state is
finished: that is the figure, in images per second. The sources are CMU walk
BVH and the whole LSPET pool (or its first --max-images images) from
../shared/data when it is there, else the tiny in-repo fixture
(tests/fixtures/synth), and the script says which. From the fastest run it
also prints how long the paper-scale job (--paper-images, 2M: 12k poses x
180 views, the paper's Table 3) would take on this machine. Redis is SYNTH_REDIS_URL (default redis://127.0.0.1:6379/0);
the script uses its own queue name and short-lived keys, and flushes nothing.

Prints a table, then one JSON line (the last line of the output):
{"images": M, "data": "...", "cpus": C, "runs": [{"workers": N, "images_per_s": ...}, ...],
 "paper_job_hours": ..., ...}
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import redis

from services.synth import jobs
from services.synth.config import Settings
from services.synth.schemas import SynthesisSpec

REPO = Path(__file__).resolve().parents[1]

SHARED_DATA = REPO.parent / "shared" / "data"
FIXTURE = REPO / "tests" / "fixtures" / "synth"


def sources(max_images: int | None) -> tuple[Path, dict, str]:
    """(data root, spec fields for the sources, label of the data used)."""
    if (SHARED_DATA / "lspet" / "joints.mat").is_file() and (SHARED_DATA / "cmu" / "walk").is_dir():
        limit = {} if max_images is None else {"max_images": max_images}
        which = "all of lspet" if max_images is None else f"lspet first {max_images}"
        return SHARED_DATA, {"mocap_sources": [{"format": "bvh", "path": "cmu/walk"}],
                             "image_sources": [{"format": "lsp", "path": "lspet"}],
                             **limit}, f"../shared/data (cmu/walk, {which})"
    return FIXTURE, {"mocap_sources": [{"format": "bvh", "path": "mocap/walk.bvh"}],
                     "image_sources": [{"format": "lsp", "path": "lsp"}]}, "in-repo fixture"


def run_job(conn: redis.Redis, settings: Settings, spec: SynthesisSpec, timeout_s: float) -> dict:
    """Submit a job, wait for it to end; returns {"wall_s", "chunk_s", "state"}."""
    t0 = time.perf_counter()
    job_id = jobs.submit_job(conn, settings, spec)
    while True:
        status = jobs.get_status(conn, job_id)
        if status.state.is_terminal:
            break
        if time.perf_counter() - t0 > timeout_s:
            raise TimeoutError(f"job {job_id} still {status.state.value} after {timeout_s}s")
        time.sleep(0.05)
    if status.state.value != "finished":
        raise RuntimeError(f"job {job_id} {status.state.value}: {status.failure}")
    return {"wall_s": time.perf_counter() - t0, "chunk_s": status.timings.chunk_s}


def bench(workers: int, args, data_root: Path, source_spec: dict, redis_url: str, out_root: Path) -> dict:
    queue = f"synth-bench-{uuid.uuid4().hex[:8]}"
    env = {**os.environ, "SYNTH_REDIS_URL": redis_url, "SYNTH_DATA_ROOT": str(data_root),
           "SYNTH_OUTPUT_ROOT": str(out_root), "SYNTH_QUEUE": queue, "SYNTH_JOB_TTL_S": "3600",
           "SYNTH_HEARTBEAT_S": "2", "SYNTH_MAINTENANCE_S": "5"}
    settings = Settings(redis_url=redis_url, data_root=data_root, output_root=out_root, queue=queue,
                        job_ttl_s=3600)
    conn = redis.Redis.from_url(redis_url)
    logs = [open(out_root / f"worker-{workers}-{i}.log", "wb") for i in range(workers)]
    procs = [subprocess.Popen([sys.executable, "-m", "services.synth.worker", "--log-level", "WARNING"],
                              cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT) for log in logs]
    try:
        warm = SynthesisSpec(**source_spec, num_poses=workers * 2, views_per_pose=1, shard_size=1,
                             seed=1, output=f"{queue}-warmup")
        run_job(conn, settings, warm, args.timeout)
        spec = SynthesisSpec(**source_spec, num_poses=args.images // args.views, views_per_pose=args.views,
                             shard_size=args.shard_size, seed=args.seed, output=f"{queue}-run")
        result = run_job(conn, settings, spec, args.timeout)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=30)
        for log in logs:
            log.close()
        conn.close()
    images = spec.total_images
    return {"workers": workers, "images": images, "wall_s": round(result["wall_s"], 2),
            "images_per_s": round(images / result["wall_s"], 2),
            "chunk_images_per_s": round(images / result["chunk_s"], 2)}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=400)
    parser.add_argument("--views", type=int, default=10, help="views per pose")
    parser.add_argument("--shard-size", type=int, default=50)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--max-images", type=int, default=None,
                        help="2D pool images (real data only; default: all of LSPET)")
    parser.add_argument("--paper-images", type=int, default=12000 * 180,
                        help="images of the paper-scale job to estimate (12k poses x 180 views)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timeout", type=float, default=1800.0)
    args = parser.parse_args(argv)
    redis_url = os.environ.get("SYNTH_REDIS_URL", "redis://127.0.0.1:6379/0")
    data_root, source_spec, label = sources(args.max_images)
    runs = []
    with tempfile.TemporaryDirectory(prefix="synth-bench-") as tmp:
        for n in args.workers:
            runs.append(bench(n, args, data_root, source_spec, redis_url, Path(tmp)))
    base = runs[0]["images_per_s"]
    print(f"data: {label}; {os.cpu_count()} CPUs; {args.images // args.views * args.views} images, "
          f"shards of {args.shard_size}, warm workers")
    print(f"{'workers':>7} {'images':>7} {'wall s':>8} {'images/s':>9} {'speed-up':>9} {'per-chunk images/s':>19}")
    for r in runs:
        print(f"{r['workers']:>7} {r['images']:>7} {r['wall_s']:>8.2f} {r['images_per_s']:>9.2f} "
              f"{r['images_per_s'] / base:>9.2f} {r['chunk_images_per_s']:>19.2f}")
    fastest = max(runs, key=lambda r: r["images_per_s"])
    hours = args.paper_images / fastest["images_per_s"] / 3600
    print(f"paper-scale job: {args.paper_images:,} images at {fastest['images_per_s']:.1f} images/s "
          f"({fastest['workers']} workers) -> {hours:.1f} h on this machine")
    load = [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None
    summary = {"images": runs[0]["images"], "shard_size": args.shard_size, "data": label,
               "cpus": os.cpu_count(), "load_1_5_15": load, "runs": runs,
               "speedup": {str(r["workers"]): round(r["images_per_s"] / base, 2) for r in runs},
               "paper_images": args.paper_images, "paper_job_hours": round(hours, 2)}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
