"""The real photos of a lifted folder's validation split, as an id list for ``--include-ids``.

    python -m scripts.own_split_ids LIFTED_DIR --out FILE [--val-fraction 0.05] [--min-visible 10]

A run trained on lifted photos (``services.train lift``) holds out the samples whose key hashes
under ``val_fraction`` (``services.train.data.in_split``; the keys count the usable pool photos in
file order, so the same photos in every run while the pool stays the same). Those photos are real,
never trained on as crops (the synthesis may still paste their patches into mosaics), and not the
held-out ones of recipes/default/val_ids.json: a second set of real photos to check a choice made on
the held-out ones (``benchmarks/flip_decodes.py --include-ids``).
The rule of the held-out list applies (``--min-visible``: at least that many of the 14 joints
annotated visible). Writes ``{"source", "rule", "ids"}`` and prints the count.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

from services.train.config import Settings
from services.train.data import iter_shard
from services.train.labels import in_split
from shared.shards import list_shards


def own_split_ids(lifted: Path, val_fraction: float, min_visible: int, errors: Counter | None = None) -> list[str]:
    """The source ids of the lifted samples in the "val" split with >= ``min_visible`` visible joints, sorted.

    Unreadable shards and samples are skipped and counted into ``errors``."""
    ids: set[str] = set()
    errors = Counter() if errors is None else errors
    for shard in list_shards(lifted):
        for key, _, label in iter_shard(shard, errors):
            if in_split(label, key, "val", val_fraction) and sum(label["visibility"]) >= min_visible:
                ids.update(label["source_ids"])
    return sorted(ids)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("lifted", type=Path, help="a lift's output folder")
    parser.add_argument("--out", type=Path, required=True, help="the id list to write (JSON)")
    parser.add_argument("--val-fraction", type=float, default=Settings().val_fraction)
    parser.add_argument("--min-visible", type=int, default=10)
    args = parser.parse_args(argv)
    errors: Counter = Counter()
    ids = own_split_ids(args.lifted, args.val_fraction, args.min_visible, errors)
    if not ids:
        sys.exit(f"no lifted sample of {args.lifted} is in the val split ({dict(errors) or 'no read errors'})")
    args.out.write_text(json.dumps({
        "source": str(args.lifted),
        "rule": f"lifted samples in the val split ({args.val_fraction}) with >= {args.min_visible} visible joints",
        "ids": ids}, indent=1) + "\n")
    print(f"{len(ids)} ids -> {args.out}" + (f"; skipped: {dict(errors)}" if errors else ""))


if __name__ == "__main__":
    main()
