"""Synthesise a whole job in this process, without Redis: shards, manifest, contact sheet.

    python -m services.synth.local --mocap bvh:../shared/data/cmu/walk \\
        --images lsp:../shared/data/lspet --num-poses 100 --views-per-pose 18 \\
        --seed 0 --shard-size 500 --out runs/walk-lspet

The pictures in docs/ come from
    python -m services.synth.local --mocap h36m:../shared/data/h36m bvh:../shared/data/cmu \\
        --images lsp:../shared/data/lspet --num-poses 16 --views-per-pose 1 --seed 1 \\
        --shard-size 16 --out runs/docs --contact-sheet docs/contact_sheet.png \\
        --mosaic-sheet docs/mosaic_vs_blended.png

The samples, shard names and shard bytes are those of the RQ service for the
same spec (both run ``shared.synthesis.iter_samples`` chunk by chunk and
write through ``ShardWriter``), so a local run can stand in for a job.
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from services.common.cli import progress_bar, source_arg
from shared.errors import PoseError
from shared.matching import PoolIndex, build_index
from shared.mocap import build_library
from shared.render import contact_sheet, tile_images
from shared.shards import (chunk_range, claim_output, code_version, decode_jpeg, iter_shard, shard_name,
                           write_manifest)
from shared.sources import check_excluded, load_pool, read_id_list
from shared.synthesis import compose_image, sample_key, write_shard

log = logging.getLogger("services.synth.local")

#: Samples shown on the contact sheet, spread evenly over the job.
SHEET_SAMPLES = 16
#: Of those, the ones shown on the mosaic sheet (mosaic | blended pairs).
MOSAIC_SHEET_SAMPLES = 6


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m services.synth.local", description=__doc__.split("\n\n")[0])
    parser.add_argument("--mocap", type=source_arg, nargs="+", required=True, metavar="FORMAT:PATH",
                        help="MoCap sources: bvh:FILE_OR_FOLDER or h36m:NPZ_OR_FOLDER")
    parser.add_argument("--images", type=source_arg, nargs="+", required=True, metavar="FORMAT:PATH",
                        help="2D sources: lsp:FOLDER, coco:JSON or mpii:JSON")
    parser.add_argument("--num-poses", type=int, required=True)
    parser.add_argument("--views-per-pose", type=int, default=180)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--shard-size", type=int, default=1000)
    parser.add_argument("--max-images", type=int, default=None, help="cap on the 2D images in the pool")
    parser.add_argument("--no-mirror", action="store_true", help="do not add mirrored pool entries")
    parser.add_argument("--exclude-ids", type=Path, default=None,
                        help="JSON list of 2D image ids (or {\"ids\": [...]}) kept out of the pool, e.g. a "
                             "validation set")
    parser.add_argument("--workers", type=int, default=1, help="processes sharing the chunks (forked)")
    parser.add_argument("--out", type=Path, required=True,
                        help="output folder (shards, manifest.json); rerunning the same command resumes")
    parser.add_argument("--contact-sheet", type=Path, default=None,
                        help="PNG of 16 samples with their skeletons (default: OUT/contact_sheet.png)")
    parser.add_argument("--mosaic-sheet", type=Path, default=None,
                        help=f"also write a PNG of the first {MOSAIC_SHEET_SAMPLES} contact-sheet samples, "
                             "each unblended mosaic beside its blended image")
    return parser


def sheet_numbers(total: int, count: int = SHEET_SAMPLES) -> set[int]:
    """Image numbers of the contact sheet: ``count`` spread evenly over [0, total)."""
    return {k * total // count for k in range(count)} if total >= count else set(range(total))


def job_spec(args: argparse.Namespace) -> dict:
    """The job's spec as stored in spec.json and the manifest."""
    return {"mocap_sources": [{"format": f, "path": str(p)} for f, p in args.mocap],
            "image_sources": [{"format": f, "path": str(p)} for f, p in args.images],
            "num_poses": args.num_poses, "views_per_pose": args.views_per_pose, "seed": args.seed,
            "shard_size": args.shard_size, "max_images": args.max_images, "mirror": not args.no_mirror,
            "exclude_ids": str(args.exclude_ids) if args.exclude_ids else None}


def synthesize_chunks(library, index: PoolIndex, args: argparse.Namespace, chunks: list[int], total: int,
                      position: int = 0) -> None:
    """Write the shards of the given chunks (each atomically, one after the other)."""
    images = sum(stop - start for start, stop in (chunk_range(c, args.shard_size, total) for c in chunks))
    with progress_bar(total=images, unit="img", desc=f"synthesis[{position}]", position=position) as progress:
        for chunk in chunks:
            start, stop = chunk_range(chunk, args.shard_size, total)
            write_shard(args.out / shard_name(chunk), library, index, args.seed, args.num_poses,
                        args.views_per_pose, start, stop, on_sample=lambda _: progress.update(1))


def run_workers(library, index: PoolIndex, args: argparse.Namespace, todo: list[int], total: int) -> None:
    """Share the chunks among --workers forked processes (the pool is shared copy-on-write)."""
    workers = max(1, min(args.workers, len(todo)))
    if workers == 1:
        synthesize_chunks(library, index, args, todo, total)
        return
    ctx = multiprocessing.get_context("fork")
    procs = [ctx.Process(target=synthesize_chunks, args=(library, index, args, todo[w::workers], total, w))
             for w in range(workers)]
    for proc in procs:
        proc.start()
    for proc in procs:
        proc.join()
    failed = [p.exitcode for p in procs if p.exitcode != 0]
    if failed:
        raise RuntimeError(f"{len(failed)} synthesis worker(s) failed (exit codes {failed}); rerun to resume")


def run(args: argparse.Namespace) -> dict:
    """Synthesise the job described by parsed arguments; returns the manifest.

    Complete shards already in OUT (from an interrupted run of the same spec)
    are kept, so running the same command again resumes the job.
    """
    spec = job_spec(args)
    claim_output(args.out, spec)
    exclude = read_id_list(args.exclude_ids) if args.exclude_ids else None
    library = build_library(args.mocap)
    pool = load_pool(args.images, mirror=not args.no_mirror, max_images=args.max_images, exclude_ids=exclude)
    check_excluded(pool, exclude)  # held-out photos must provably stay out
    index = build_index(pool)
    log.info("library: %d poses; pool: %d entries", len(library), len(index.pool))
    total = args.num_poses * args.views_per_pose
    num_chunks = -(-total // args.shard_size)
    shards = [args.out / shard_name(c) for c in range(num_chunks)]
    todo = [c for c in range(num_chunks) if not shards[c].exists()]
    if len(todo) < num_chunks:
        log.info("resuming: %d of %d shards are complete already", num_chunks - len(todo), num_chunks)
    run_workers(library, index, args, todo, total)
    counts = {"images": total, "shards": num_chunks, "num_poses": args.num_poses,
              "views_per_pose": args.views_per_pose, "library_poses": len(library), "pool_entries": len(index.pool),
              "library_stats": library.stats, "pool_stats": pool.stats}
    manifest = write_manifest(args.out, spec, counts, shards, code_version())
    write_sheets(args, index, shards, total)
    log.info("wrote %d images in %d shards to %s", total, num_chunks, args.out)
    return manifest


def write_sheets(args: argparse.Namespace, index: PoolIndex, shards: list[Path], total: int) -> None:
    """The contact sheet (and optionally the mosaic sheet) from samples read back from the shards."""
    keys = {sample_key(n) for n in sheet_numbers(total)}
    sheet = [(decode_jpeg(jpeg), np.array(label["pose_2d"])) for shard in shards
             for key, jpeg, label in iter_shard(shard) if key in keys]
    sheet_path = args.contact_sheet or args.out / "contact_sheet.png"
    sheet_path.parent.mkdir(parents=True, exist_ok=True)
    images, poses = zip(*sheet)
    cv2.imwrite(str(sheet_path), contact_sheet(list(images), list(poses)))
    if args.mosaic_sheet is not None:
        write_mosaic_sheet(args.mosaic_sheet, index, poses[:MOSAIC_SHEET_SAMPLES])
    log.info("contact sheet: %s", sheet_path)


def write_mosaic_sheet(path: Path, index: PoolIndex, poses_2d: Sequence[np.ndarray]) -> None:
    """PNG of (mosaic, blended) pairs for 2D poses, two pairs per row.

    Each pose is composed again (the engine is deterministic) to get at its
    mosaic; from the float32 pose a shard stores, the matches can differ from
    the sample's where two pool entries cost nearly the same.
    """
    tiles = []
    for pose_2d in poses_2d:
        composite = compose_image(index, np.asarray(pose_2d, np.float64))
        tiles += [composite.mosaic, composite.image]
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), tile_images(tiles, 4))


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    parser = build_parser()
    args = parser.parse_args(argv)
    if min(args.num_poses, args.views_per_pose, args.shard_size, args.workers) < 1 or args.seed < 0:
        parser.error("--num-poses, --views-per-pose, --shard-size and --workers must be >= 1, --seed >= 0")
    try:
        run(args)
    except PoseError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
