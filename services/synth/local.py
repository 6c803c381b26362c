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
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from services.synth.jobs import chunk_range, code_version, shard_name
from shared.errors import PoseError
from shared.matching import PoolIndex, build_index
from shared.mocap import build_library
from shared.render import contact_sheet, tile_images
from shared.shards import ShardWriter, encode_jpeg, write_manifest
from shared.sources import load_pool
from shared.synthesis import compose_image, iter_samples, sample_key

log = logging.getLogger("services.synth.local")

#: Samples shown on the contact sheet, spread evenly over the job.
SHEET_SAMPLES = 16
#: Of those, the ones shown on the mosaic sheet (mosaic | blended pairs).
MOSAIC_SHEET_SAMPLES = 6


def parse_source(text: str) -> tuple[str, Path]:
    """``FORMAT:PATH`` -> (format, Path); the path may itself contain ':'."""
    fmt, sep, path = text.partition(":")
    if not sep or not fmt or not path:
        raise argparse.ArgumentTypeError(f"expected FORMAT:PATH, got {text!r}")
    return fmt, Path(path)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m services.synth.local", description=__doc__.split("\n\n")[0])
    parser.add_argument("--mocap", type=parse_source, nargs="+", required=True, metavar="FORMAT:PATH",
                        help="MoCap sources: bvh:FILE_OR_FOLDER or h36m:NPZ_OR_FOLDER")
    parser.add_argument("--images", type=parse_source, nargs="+", required=True, metavar="FORMAT:PATH",
                        help="2D sources: lsp:FOLDER, coco:JSON or mpii:JSON")
    parser.add_argument("--num-poses", type=int, required=True)
    parser.add_argument("--views-per-pose", type=int, default=180)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--shard-size", type=int, default=1000)
    parser.add_argument("--max-images", type=int, default=None, help="cap on the 2D images in the pool")
    parser.add_argument("--no-mirror", action="store_true", help="do not add mirrored pool entries")
    parser.add_argument("--out", type=Path, required=True, help="output folder (shards, manifest.json)")
    parser.add_argument("--contact-sheet", type=Path, default=None,
                        help="PNG of 16 samples with their skeletons (default: OUT/contact_sheet.png)")
    parser.add_argument("--mosaic-sheet", type=Path, default=None,
                        help=f"also write a PNG of the first {MOSAIC_SHEET_SAMPLES} contact-sheet samples, "
                             "each unblended mosaic beside its blended image")
    return parser


def sheet_numbers(total: int, count: int = SHEET_SAMPLES) -> set[int]:
    """Image numbers of the contact sheet: ``count`` spread evenly over [0, total)."""
    return {k * total // count for k in range(count)} if total >= count else set(range(total))


def run(args: argparse.Namespace) -> dict:
    """Synthesise the job described by parsed arguments; returns the manifest."""
    library = build_library(args.mocap)
    index = build_index(load_pool(args.images, mirror=not args.no_mirror, max_images=args.max_images))
    log.info("library: %d poses; pool: %d entries", len(library), len(index.pool))
    total = args.num_poses * args.views_per_pose
    num_chunks = -(-total // args.shard_size)
    on_sheet, sheet = sheet_numbers(total), []
    shards = []
    with tqdm(total=total, unit="img", desc="synthesis") as progress:
        for chunk in range(num_chunks):
            start, stop = chunk_range(chunk, args.shard_size, total)
            path = args.out / shard_name(chunk)
            with ShardWriter(path) as writer:
                for n, sample in iter_samples(library, index, args.seed, args.num_poses, args.views_per_pose,
                                              start, stop):
                    writer.write(sample_key(n), encode_jpeg(sample.image), sample.label())
                    if n in on_sheet:
                        sheet.append((sample.image, sample.pose_2d))
                    progress.update(1)
            shards.append(path)
    spec = {"mocap_sources": [{"format": f, "path": str(p)} for f, p in args.mocap],
            "image_sources": [{"format": f, "path": str(p)} for f, p in args.images],
            "num_poses": args.num_poses, "views_per_pose": args.views_per_pose, "seed": args.seed,
            "shard_size": args.shard_size, "max_images": args.max_images, "mirror": not args.no_mirror}
    counts = {"images": total, "shards": num_chunks, "num_poses": args.num_poses,
              "views_per_pose": args.views_per_pose, "library_poses": len(library), "pool_entries": len(index.pool)}
    manifest = write_manifest(args.out, spec, counts, shards, code_version())
    sheet_path = args.contact_sheet or args.out / "contact_sheet.png"
    images, poses = zip(*sheet)
    write_png(sheet_path, contact_sheet(list(images), [np.asarray(p) for p in poses]))
    if args.mosaic_sheet is not None:
        write_mosaic_sheet(args.mosaic_sheet, index, poses[:MOSAIC_SHEET_SAMPLES])
    log.info("wrote %d images in %d shards to %s; contact sheet %s", total, num_chunks, args.out, sheet_path)
    return manifest


def write_png(path: Path, image: np.ndarray) -> None:
    """Write a BGR image as a maximally compressed PNG, creating the folder."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"cannot write {path}")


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
    write_png(path, tile_images(tiles, 4))


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    parser = build_parser()
    args = parser.parse_args(argv)
    if min(args.num_poses, args.views_per_pose, args.shard_size) < 1 or args.seed < 0:
        parser.error("--num-poses, --views-per-pose and --shard-size must be >= 1, --seed >= 0")
    try:
        run(args)
    except PoseError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
