"""Speed of the whole synthesis path in one process, one thread, exact search.

    python -m benchmarks.synth_bench --pool 18000 --images 300
    python -m benchmarks.synth_bench --pool 80000 --images 300

Per image: a MoCap pose from a random view (``camera.view_pose``), the exact
per-joint search (``matching.search``), probability maps and index map,
warps of the images in use, pose-aware blending and JPEG encoding
(``shards.encode_jpeg``): everything ``shared.synthesis.iter_samples`` and a
shard writer do, minus the tar write. OpenCV is held to one thread, so the
figure is per core.

The pool is LSPET from ../shared/data/lspet, mirrored (17,650 entries after
the loader's filters). A larger --pool replicates its entries with a 1.5 px
jitter of every joint (paper scale is 80k); a smaller one takes the first N.
The queries come from H3.6M S1 and the CMU BVH clips. Without the data the
script falls back to a synthetic pool of random poses on noise images and
random MoCap-like poses, and says so. The stages of the first --warmup images
(numba compilation, caches) are not counted.

Prints a per-stage table, then one JSON line (last line of the output):
{"pool": N, "images": M, "images_per_s": ..., "exact_search": true, "stages_ms": {...}, ...}
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]

from shared.camera import sample_views, view_pose
from shared.matching import build_index
from shared.shards import encode_jpeg
from shared.skeleton import NUM_JOINTS
from shared.sources import Pool
from shared.synthesis import compose_image

DATA = REPO.parent / "shared" / "data"
REPLICA_JITTER_PX = 1.5
STAGES = ("view", "search", "maps", "warp", "blend", "jpeg")
CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}


def lspet_pool() -> Pool | None:
    from shared.sources import load_pool
    folder = DATA / "lspet"
    return load_pool([("lsp", folder)]) if (folder / "joints.mat").is_file() else None


def synthetic_pool(n: int, rng: np.random.Generator) -> Pool:
    """n random poses (a template under random similarities, jittered) on 400 noise images."""
    template = np.array([[95, 190], [97, 150], [100, 110], [120, 110], [123, 150], [125, 190], [80, 110],
                         [85, 85], [95, 60], [125, 60], [135, 85], [140, 110], [110, 55], [110, 30]], float) - 110
    angle, scale = rng.normal(0, 0.6, n), rng.uniform(0.6, 1.2, n)
    c, s = scale * np.cos(angle), scale * np.sin(angle)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    poses = np.einsum("nab,kb->nka", rot, template) + 120 + rng.normal(0, 12, (n, NUM_JOINTS, 2))
    images = [cv2.resize(rng.integers(0, 256, (24, 24, 3), dtype=np.uint8), (240, 240)) for _ in range(400)]
    return Pool(poses.astype(np.float32), rng.random((n, NUM_JOINTS)) > 0.12, rng.integers(0, 400, n),
                rng.random(n) < 0.5, images, [f"synthetic/{k}" for k in range(n)])


def resize_pool(pool: Pool, n: int, rng: np.random.Generator) -> Pool:
    """The first n entries, or all of them plus jittered replicas up to n."""
    if n <= len(pool):
        pick = np.arange(n)
        poses = pool.poses[pick]
    else:
        pick = np.concatenate([np.arange(len(pool)), rng.integers(0, len(pool), n - len(pool))])
        poses = pool.poses[pick].copy()
        poses[len(pool):] += rng.normal(0, REPLICA_JITTER_PX, poses[len(pool):].shape).astype(np.float32)
    ids = [pool.ids[k] if r < len(pool) else f"{pool.ids[k]}#rep{r}" for r, k in enumerate(pick)]
    return Pool(poses, pool.visible[pick], pool.image_index[pick], pool.mirrored[pick], pool.images, ids, pool.stats)


def mocap_poses(rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """(M, 14, 3) mm world-frame query poses and where they came from."""
    sources = [(f, p) for f, p in (("h36m", DATA / "h36m" / "S1.npz"), ("bvh", DATA / "cmu")) if p.exists()]
    if sources:
        from shared.mocap import build_library
        return build_library(sources).poses.astype(np.float64), "+".join(f"{f}:{p.name}" for f, p in sources)
    standing = np.array([[-100, 0, -900], [-100, 10, -480], [-100, 0, -50], [100, 0, -50], [100, 10, -480],
                         [100, 0, -900], [-250, 0, 0], [-220, 0, 250], [-180, 0, 450], [180, 0, 450],
                         [220, 0, 250], [250, 0, 0], [0, 0, 500], [0, 0, 750]], float)
    return standing + rng.normal(0, 80, (500, NUM_JOINTS, 3)), "synthetic"


def run(pool_size: int, num_images: int, warmup: int, seed: int, clock_name: str) -> dict:
    cv2.setNumThreads(1)
    clock = CLOCKS[clock_name]
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    base = lspet_pool()
    source = "lspet (mirrored)" if base is not None else "synthetic (../shared/data/lspet absent)"
    base = base if base is not None else synthetic_pool(min(pool_size, 20000), rng)
    pool = resize_pool(base, pool_size, rng)
    load_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    index = build_index(pool)
    index_s = time.perf_counter() - t0
    library, mocap_source = mocap_poses(rng)

    timings: dict[str, float] = {}
    for n in range(warmup + num_images):
        if n == warmup:
            timings.clear()
            started_wall, started_cpu = time.perf_counter(), time.process_time()
        start = clock()
        azimuth, elevation, distance = (float(x[0]) for x in sample_views(rng, 1))
        _, pose_2d, _ = view_pose(library[rng.integers(len(library))], azimuth, elevation, distance)
        timings["view"] = timings.get("view", 0.0) + 1e3 * (clock() - start)
        composite = compose_image(index, pose_2d, timings=timings, clock=clock)
        start = clock()
        encode_jpeg(composite.image)
        timings["jpeg"] = timings.get("jpeg", 0.0) + 1e3 * (clock() - start)
    wall, cpu = time.perf_counter() - started_wall, time.process_time() - started_cpu
    seconds = {"wall": wall, "cpu": cpu}[clock_name]
    stages_ms = {k: round(timings[k] / num_images, 3) for k in STAGES}
    return {
        "pool": len(pool), "images": num_images, "images_per_s": round(num_images / seconds, 2),
        "exact_search": True, "stages_ms": stages_ms, "ms_per_image": round(1e3 * seconds / num_images, 3),
        "clock": clock_name, "wall_images_per_s": round(num_images / wall, 2),
        "cpu_images_per_s": round(num_images / cpu, 2),
        "pool_source": source, "mocap_source": mocap_source, "load_s": round(load_s, 2),
        "index_s": round(index_s, 2), "threads": 1, "cpu": platform.processor() or platform.machine(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pool", type=int, default=18000, help="pool entries N")
    parser.add_argument("--images", type=int, default=200, help="timed images M")
    parser.add_argument("--warmup", type=int, default=5, help="untimed images first")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                        help="what images_per_s and the stages count: wall time, or this process's CPU "
                             "time (per-core speed on a machine that other work shares)")
    args = parser.parse_args()
    if args.pool < 1 or args.images < 1:
        parser.error("--pool and --images must be >= 1")
    result = run(args.pool, args.images, args.warmup, args.seed, args.clock)
    total = sum(result["stages_ms"].values())
    print(f"pool {result['pool']} ({result['pool_source']}), queries {result['mocap_source']}, "
          f"index built in {result['index_s']} s")
    print(f"{'stage':<8} {'ms/image':>9} {'share':>7}")
    for stage, ms in result["stages_ms"].items():
        print(f"{stage:<8} {ms:>9.2f} {100 * ms / total:>6.1f}%")
    print(f"{'total':<8} {result['ms_per_image']:>9.2f}   -> {result['images_per_s']:.1f} images/s "
          f"(1 thread, {result['clock']} clock; wall {result['wall_images_per_s']}, cpu {result['cpu_images_per_s']})")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
