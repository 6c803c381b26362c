"""The shipped weights on the held-out real photos at several test-time zooms.

    python -m benchmarks.zoom_sweep
    python -m benchmarks.zoom_sweep --weights models/default/weights.pt --lsp ../shared/data/lspet \\
        --include-ids recipes/default/val_ids.json --zooms 1 1.009 1.03 1.05 1.1 1.15 1.2

Each held-out photo is cut out with the normalisation box (``services.train eval``'s
crop) and answered by the weights' served graph (the hybrid's 2D branch with
the test-time flip, in torch: ``export.check_parity`` holds the ONNX file
to it) built with each zoom (``models.ExportGraph``): the network sees the crop's
centre enlarged (``models.zoom_centre``, the side rounded to a whole even
number of px, so the zoom served is the row's) and its 2D answer is mapped
back into the crop. 2D error over the 13 joints, on each half of the photos
(file order) and per group as in the paper's Table 4. ``--pairs`` adds a row
per pair of the zooms: their two answers averaged (a test-time ensemble over
zooms, at twice the served graph's compute).
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np
import torch

from benchmarks.flip_decodes import error_rows, held_out_crops, print_rows
from services.train.checkpoint import graph_from_checkpoint, load_checkpoint
from shared.camera import CROP_SIZE
from shared.sources import read_id_list


REPO = Path(__file__).resolve().parents[1]
ZOOMS = (1.0, 1.009, 1.03, 1.05, 1.1, 1.15, 1.2)


@torch.no_grad()
def zoomed_answers(ckpt: dict, images: torch.Tensor, zooms: tuple[float, ...], batch_size: int = 32
                   ) -> dict[float, np.ndarray]:
    """{zoom served: (N, 14, 2) px}, the top answer's 2D pose of the checkpoint's flipped graph at each zoom
    for images (N, 3, 220, 220) float32 RGB 0..255."""
    answers = {}
    for zoom in zooms:
        graph, _ = graph_from_checkpoint(ckpt, top_k=1, flip=True, zoom=zoom)
        answers[graph.zoom] = torch.cat([graph(images[s:s + batch_size])[3][:, 0]
                                         for s in range(0, len(images), batch_size)]).numpy()
    return answers


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", type=Path, default=REPO / "models" / "default" / "weights.pt")
    parser.add_argument("--lsp", type=Path, default=REPO.parent / "shared" / "data" / "lspet")
    parser.add_argument("--include-ids", type=Path, default=REPO / "recipes" / "default" / "val_ids.json")
    parser.add_argument("--zooms", type=float, nargs="+", default=list(ZOOMS))
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--pairs", action="store_true", help="also each pair of zooms' answers averaged")
    args = parser.parse_args()
    ckpt = load_checkpoint(args.weights)
    if ckpt["head"] != "hybrid":
        parser.error(f"{args.weights} is a {ckpt['head']!r} model; this study needs the hybrid head")
    images, gt, visible = held_out_crops(args.lsp, read_id_list(args.include_ids))
    answers = zoomed_answers(ckpt, images, tuple(args.zooms), args.batch_size)
    named = {f"zoom {z:.4f} ({round(CROP_SIZE * z)} px)": a for z, a in answers.items()}
    if args.pairs:
        named.update({f"zooms {a:.4f} and {b:.4f}, answers averaged": 0.5 * (answers[a] + answers[b])
                      for a, b in itertools.combinations(answers, 2)})
    rows = error_rows(named, gt, visible)
    print(f"{args.weights}: {len(gt)} photos of {args.include_ids.name}, 2D error px over the 13 joints")
    print_rows("test-time zoom (side resized to, then the centre 220)", rows)
    print(json.dumps({"weights": str(args.weights), "zooms": rows}))


if __name__ == "__main__":
    main()
