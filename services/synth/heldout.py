"""A held-out-subject 3D validation shard: one MoCap subject's poses, pasted from held-out photos only.

    python -m services.synth.heldout --mocap h36m:../shared/data/h36m/S9.npz \\
        --images lsp:../shared/data/lspet --include-ids recipes/default/val_ids.json \\
        --num-poses 800 --seed 9 --out DIR

The poses are the subject's own library (``mocap.build_library``: the 5 cm rule
over that subject alone), cut to ``--num-poses`` by ``synthesis.select_poses``,
each seen from one random view (``views_per_pose`` 1, so image n depends on
(seed, n) only). The 2D pool holds only the photos of ``--include-ids`` (and
their mirrors): every other photo of the sources is left out before a single
image is decoded, and the pool is checked to hold nothing else. The samples are
made by the synthesis engine itself (``synthesis.write_shard`` through
``services.synth.local.run_workers``), so a sample is a training sample in all
but its pose and its photos. The folder gets the shards, ``manifest.json`` and a
contact sheet, like a synthesis job's; running the same command again resumes.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from shared.errors import InvalidInputError, PoseError
from shared.matching import build_index
from shared.mocap import build_library
from shared.shards import claim_output, code_version, shard_name, write_manifest
from services.common.cli import source_arg
from shared.sources import base_id, load_pool_of, read_id_list
from services.synth.local import run_workers, write_sheets

log = logging.getLogger("services.synth.heldout")

#: The defaults of the held-out shard: about 800 images, one view per pose, in shards of 200.
NUM_POSES = 800
SEED = 9
SHARD_SIZE = 200


def job_spec(args: argparse.Namespace) -> dict:
    """The shard's spec as stored in spec.json and the manifest."""
    return {"kind": "heldout_subject", "mocap_sources": [{"format": f, "path": str(p)} for f, p in args.mocap],
            "image_sources": [{"format": f, "path": str(p)} for f, p in args.images],
            "include_ids": str(args.include_ids), "num_poses": args.num_poses, "views_per_pose": 1,
            "seed": args.seed, "shard_size": args.shard_size, "mirror": True}


def build_heldout_shard(args: argparse.Namespace) -> dict:
    """Synthesise the held-out shard described by parsed arguments into ``args.out``; returns the manifest.

    Complete shards already there (of the same spec) are kept. ``counts``
    records the subject's library size, the pool's size and stats, and the
    included ids that the pool's annotation filters dropped.
    """
    # The local runner's workers and sheets read these from the namespace: one view per pose, default sheet.
    args = argparse.Namespace(**{**vars(args), "views_per_pose": 1, "contact_sheet": None, "mosaic_sheet": None})
    spec = job_spec(args)
    claim_output(args.out, spec)
    include = read_id_list(args.include_ids)
    library = build_library(args.mocap)
    if args.num_poses > len(library):
        raise InvalidInputError(f"the subject has {len(library)} distinct poses; asked for {args.num_poses}",
                                available=len(library))
    pool = load_pool_of(args.images, include)
    index = build_index(pool)
    log.info("library: %d poses; pool: %d entries of %d included ids", len(library), len(index.pool), len(include))
    total = args.num_poses
    num_chunks = -(-total // args.shard_size)
    shards = [args.out / shard_name(c) for c in range(num_chunks)]
    run_workers(library, index, args, [c for c in range(num_chunks) if not shards[c].exists()], total)
    counts = {"images": total, "shards": num_chunks, "num_poses": args.num_poses, "views_per_pose": 1,
              "library_poses": len(library), "pool_entries": len(index.pool), "library_stats": library.stats,
              "pool_stats": pool.stats, "included_ids": len(include),
              "included_ids_in_pool": len({base_id(i) for i in pool.ids})}
    manifest = write_manifest(args.out, spec, counts, shards, code_version())
    write_sheets(args, index, shards, total)
    return manifest


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m services.synth.heldout", description=__doc__.split("\n\n")[0])
    parser.add_argument("--mocap", type=source_arg, nargs="+", required=True, metavar="FORMAT:PATH",
                        help="the held-out subject's MoCap, e.g. h36m:DATA/h36m/S9.npz")
    parser.add_argument("--images", type=source_arg, nargs="+", required=True, metavar="FORMAT:PATH",
                        help="2D sources holding the held-out photos: lsp:FOLDER, coco:JSON or mpii:JSON")
    parser.add_argument("--include-ids", type=Path, required=True,
                        help="JSON list of 2D image ids (or {\"ids\": [...]}): the only photos of the pool")
    parser.add_argument("--num-poses", type=int, default=NUM_POSES, help="images (one view per pose)")
    parser.add_argument("--seed", type=int, default=SEED)
    parser.add_argument("--shard-size", type=int, default=SHARD_SIZE)
    parser.add_argument("--workers", type=int, default=1, help="processes sharing the shards (forked)")
    parser.add_argument("--out", type=Path, required=True, help="output folder; the same command again resumes")
    return parser


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    parser = build_parser()
    args = parser.parse_args(argv)
    if min(args.num_poses, args.shard_size, args.workers) < 1 or args.seed < 0:
        parser.error("--num-poses, --shard-size and --workers must be >= 1, --seed >= 0")
    try:
        manifest = build_heldout_shard(args)
    except PoseError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print({k: manifest["counts"][k] for k in ("images", "library_poses", "pool_entries", "included_ids_in_pool")})
    return 0


if __name__ == "__main__":
    sys.exit(main())
