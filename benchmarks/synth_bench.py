"""Speed of the whole synthesis path in one process, one thread, exact search,
against a naive brute-force search measured in the same run.

    python -m benchmarks.synth_bench                           # pools of 18,000 and 80,000
    python -m benchmarks.synth_bench --pools 18000 --images 300 --clock cpu

Per image: a MoCap pose from a random view (``camera.view_pose``), the exact
per-joint search (``matching.search``), probability maps and index map,
warps of the images in use, pose-aware blending and JPEG encoding
(``shards.encode_jpeg``): everything ``shared.synthesis.iter_samples`` and a
shard writer do, minus the tar write. OpenCV is held to one thread, so the
figure is per core.

The naive reference (``naive_search``) is the plain numpy brute force of the
search alone (Eq. 2-3, no maps, no blending): for each joint, every pool
entry is aligned to the query by its similarity and costed in float64, and
the argmin taken; the pool-only parts (complex poses, per-joint weights) are
computed once. Its queries/s and the ratio images/s / naive queries/s are
measured on the same pool, queries and clock in the same run.

The pool is LSPET from ../shared/data/lspet, mirrored (17,650 entries after
the loader's filters). A larger pool replicates its entries with a 1.5 px
jitter of every joint (paper scale is 80k); a smaller one takes the first N.
The queries come from H3.6M S1 and the CMU BVH clips. Without the data the
script falls back to a synthetic pool of random poses on noise images and
random MoCap-like poses, and says so. The stages of the first --warmup images
(numba compilation, caches) are not counted.

Prints the machine (CPU, load), a per-stage table per pool, then one JSON
line (last line of the output): {"images_per_s": {pool: ...},
"exact_search": true, "naive_queries_per_s": {...}, "ratio": {...}, ...}.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np

from shared.camera import sample_views, view_pose
from shared.matching import MIN_DISTANCE_PX, OCCLUSION_PENALTY_PX, build_index, search
from shared.shards import encode_jpeg
from shared.skeleton import NEIGHBOURS, NUM_JOINTS
from shared.sources import Pool
from shared.synthesis import compose_image

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
REPLICA_JITTER_PX = 1.5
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


class NaiveSearch:
    """The naive numpy brute force of Eq. 2-3 (module doc) over a whole pool."""

    def __init__(self, pool: Pool):
        visible = np.asarray(pool.visible, bool)
        poses = np.where(visible[..., None], np.asarray(pool.poses, np.float64), 0.0)
        self.zq = poses[..., 0] + 1j * poses[..., 1]  # (N, 14)
        self.visible = visible
        self.weights = []  # per joint j: (N, 14) w^j(q), normalised over q's visible k != j
        for j in range(NUM_JOINTS):
            keep = visible & (np.arange(NUM_JOINTS) != j)
            inverse = np.where(keep, 1.0 / np.maximum(np.abs(self.zq - self.zq[:, j:j + 1]), MIN_DISTANCE_PX), 0.0)
            self.weights.append(inverse / inverse.sum(axis=1, keepdims=True))

    def __call__(self, p: np.ndarray) -> np.ndarray:
        """(14,) int64 best pool entry per joint for the query p (14, 2) px."""
        zp = p[:, 0] + 1j * p[:, 1]
        matches = np.empty(NUM_JOINTS, np.int64)
        for j in range(NUM_JOINTS):
            i = NEIGHBOURS[j][int(np.argmax(np.abs(zp[list(NEIGHBOURS[j])] - zp[j])))]
            base = self.zq[:, i] - self.zq[:, j]
            candidate = self.visible[:, j] & self.visible[:, i] & (np.abs(base) >= MIN_DISTANCE_PX)
            scale = (zp[i] - zp[j]) / np.where(candidate, base, 1.0)
            aligned = zp[j] + (self.zq - self.zq[:, j:j + 1]) * scale[:, None]  # Eq. 1: q' = T(q)
            inverse_p = np.where(np.arange(NUM_JOINTS) != j, 1.0 / np.maximum(np.abs(zp - zp[j]), MIN_DISTANCE_PX), 0.0)
            wp = inverse_p / inverse_p.sum()
            terms = np.where(self.visible, (wp + self.weights[j]) * np.abs(zp - aligned), wp * OCCLUSION_PENALTY_PX)
            terms[:, j] = 0.0
            matches[j] = int(np.argmin(np.where(candidate, terms.sum(axis=1), np.inf)))  # Eq. 3
        return matches


def query_poses(library: np.ndarray, count: int, rng: np.random.Generator) -> list[np.ndarray]:
    """count (14, 2) px query poses: library poses from random views."""
    out = []
    for _ in range(count):
        azimuth, elevation, distance = (float(x[0]) for x in sample_views(rng, 1))
        out.append(view_pose(library[rng.integers(len(library))], azimuth, elevation, distance)[1])
    return out


def run_path(index, queries: list[np.ndarray], warmup: int, clock) -> tuple[float, dict[str, float]]:
    """Seconds (by clock) for the whole path on queries[warmup:], and ms per image per stage."""
    timings: dict[str, float] = {}
    for n, pose_2d in enumerate(queries):
        if n == warmup:
            timings.clear()
            started = clock()
        composite = compose_image(index, pose_2d, timings=timings, clock=clock)
        start = clock()
        encode_jpeg(composite.image)
        timings["jpeg"] = timings.get("jpeg", 0.0) + 1e3 * (clock() - start)
    seconds = clock() - started
    count = len(queries) - warmup
    return seconds, {k: timings[k] / count for k in ("search", "maps", "warp", "blend", "jpeg")}


def run_pool(base: Pool, pool_size: int, library: np.ndarray, args, clock, rng: np.random.Generator) -> dict:
    """One pool: the whole path and the naive reference, same queries and clock."""
    pool = resize_pool(base, pool_size, rng)
    t0 = time.perf_counter()
    index = build_index(pool)
    index_s = time.perf_counter() - t0
    start = clock()
    queries = query_poses(library, args.warmup + args.images, rng)  # the view sampling is part of the path
    view_ms = 1e3 * (clock() - start) / len(queries)
    seconds, stages = run_path(index, queries, args.warmup, clock)
    naive = NaiveSearch(pool)
    naive_queries = queries[args.warmup:args.warmup + args.naive_queries]
    start = clock()
    naive_matches = [naive(p) for p in naive_queries]
    naive_s = clock() - start
    agree = sum(int(np.array_equal(m, search(index, p)[0])) for m, p in zip(naive_matches, naive_queries))
    ms_per_image = 1e3 * seconds / args.images + view_ms
    return {"pool": len(pool), "images": args.images, "stages_ms": {"view": round(view_ms, 3),
            **{k: round(v, 3) for k, v in stages.items()}}, "ms_per_image": round(ms_per_image, 3),
            "images_per_s": round(1e3 / ms_per_image, 2), "naive_queries": len(naive_queries),
            "naive_queries_per_s": round(len(naive_queries) / naive_s, 3),
            "ratio": round(1e3 / ms_per_image / (len(naive_queries) / naive_s), 2),
            "naive_agrees": f"{agree}/{len(naive_queries)}", "index_s": round(index_s, 2)}


def machine() -> dict:
    """CPU, load and the commit, for the record."""
    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                                text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return {"cpu": cpu, "cores": os.cpu_count(), "load_1_5_15": [round(x, 2) for x in load], "commit": commit,
            "date": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pools", "--pool", type=int, nargs="+", default=[18000, 80000], help="pool sizes N")
    parser.add_argument("--images", type=int, default=200, help="timed images per pool")
    parser.add_argument("--naive-queries", type=int, default=6, help="queries timed for the naive reference")
    parser.add_argument("--warmup", type=int, default=5, help="untimed images first")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                        help="what every figure counts: wall time, or this process's CPU time (per-core "
                             "speed on a machine that other work shares)")
    args = parser.parse_args()
    if min(args.pools) < 1 or args.images < 1 or args.naive_queries < 1:
        parser.error("--pools, --images and --naive-queries must be >= 1")
    cv2.setNumThreads(1)
    clock = CLOCKS[args.clock]
    rng = np.random.default_rng(args.seed)
    base = lspet_pool()
    source = "lspet (mirrored)" if base is not None else "synthetic (../shared/data/lspet absent)"
    base = base if base is not None else synthetic_pool(20000, rng)
    library, mocap_source = mocap_poses(rng)
    runs = [run_pool(base, n, library, args, clock, rng) for n in args.pools]
    info = machine()
    print(f"{info['date']} commit {info['commit']}; {info['cpu']}, {info['cores']} cores, load {info['load_1_5_15']}")
    print(f"pool {source}, queries {mocap_source}; 1 thread, {args.clock} clock, {args.images} images per pool")
    stages = list(runs[0]["stages_ms"])
    print(f"{'pool':>7} " + " ".join(f"{s:>7}" for s in stages) + f" {'ms/img':>7} {'img/s':>7} "
          f"{'naive q/s':>9} {'ratio':>6} {'agree':>6}")
    for r in runs:
        print(f"{r['pool']:>7} " + " ".join(f"{r['stages_ms'][s]:>7.2f}" for s in stages)
              + f" {r['ms_per_image']:>7.2f} {r['images_per_s']:>7.1f} {r['naive_queries_per_s']:>9.2f} "
              f"{r['ratio']:>5.1f}x {r['naive_agrees']:>6}")
    print("(stages in ms per image; ratio = whole-path images/s over the naive search's queries/s, same run; "
          "agree = naive matches equal to the exact search's)")
    print(json.dumps({"images_per_s": {str(r["pool"]): r["images_per_s"] for r in runs}, "exact_search": True,
                      "naive_queries_per_s": {str(r["pool"]): r["naive_queries_per_s"] for r in runs},
                      "ratio": {str(r["pool"]): r["ratio"] for r in runs}, "runs": runs, "clock": args.clock,
                      "pool_source": source, "mocap_source": mocap_source, "threads": 1, **info}))


if __name__ == "__main__":
    main()
