"""A hybrid model on the held-out real photos under warped variants of each crop.

    python -m benchmarks.crop_variants
    python -m benchmarks.crop_variants --model-dir models/default --lsp ../shared/data/lspet \\
        --include-ids recipes/default/val_ids.json

Each held-out photo is cut out with the normalisation box (1.4 x the joints'
extent, 220 px, as ``services.train eval`` does), then warped about the
crop's centre: zoomed by a scale s (s < 1 shrinks the person, black beyond
the crop) and/or shifted by (dx, dy) px. The model's 2D pose of a variant is
mapped back through the inverse warp, so every error is in px of the 1.4
box's 220 frame and the rows compare. Three tables:
- crop size: one variant per crop, as if the box were 1.4 / s times the
  joints' extent (what a user's looser or tighter crop costs);
- crop position: one variant per crop, the person moved off the crop's
  centre (what a detector's off-centre box costs);
- test-time augmentation: the 2D poses of several variants averaged.
2D error over the 13 joints, per group as in the paper's Table 4. Only the
hybrid head: its hypotheses share one 2D pose, so averaging them is sound.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from services.train.evaluation import evaluate_pool, format_table
from services.train.predictors import OnnxPredictor, Predictor
from shared.camera import BOX_SCALE, CROP_SIZE, apply_affine, zoom_affine
from shared.sources import load_pool, read_id_list


REPO = Path(__file__).resolve().parents[1]
#: (scale, dx px, dy px) variants.
CROP_SIZES = ((1.0, 0, 0), (0.7, 0, 0), (0.8, 0, 0), (0.9, 0, 0), (1.1, 0, 0), (1.25, 0, 0))
ZOOMS = ((1.0, 0, 0), (0.9, 0, 0), (1.1, 0, 0))
SHIFTS = ((1.0, 0, 0), (1.0, 8, 0), (1.0, -8, 0), (1.0, 0, 8), (1.0, 0, -8))
#: The person off the crop's centre by this many px of the 220 frame, each way.
OFF_CENTRE_PX = 16
CROP_POSITIONS = {"centred": ((1.0, 0, 0),),
                  **{f"{OFF_CENTRE_PX} px {way}": ((1.0, OFF_CENTRE_PX * du, OFF_CENTRE_PX * dv),)
                     for way, du, dv in (("right", 1, 0), ("left", -1, 0), ("down", 0, 1), ("up", 0, -1))}}
AUGMENTATIONS = {"as given": ZOOMS[:1], "zoom 0.9 / 1 / 1.1": ZOOMS, "shift 8 px, five positions": SHIFTS,
                 "zoom and shift, seven": ZOOMS + SHIFTS[1:]}


class VariantPredictor:
    """A predictor answering with the mean 2D pose of warped variants of each crop (mapped back)."""

    def __init__(self, base: Predictor, variants: tuple[tuple[float, float, float], ...]) -> None:
        self.base, self.name, self.top_k = base, f"{base.name}+{len(variants)} variants", base.top_k
        self.affines = [zoom_affine(CROP_SIZE, CROP_SIZE, *v) for v in variants]

    def predict(self, images: np.ndarray) -> dict[str, np.ndarray]:
        """images (B, 3, 220, 220) float32 RGB 0..255 -> the base's answers, poses_2d averaged over the variants."""
        outs, poses = None, []
        for affine in self.affines:
            warped = np.stack([cv2.warpAffine(im.transpose(1, 2, 0), affine, (CROP_SIZE, CROP_SIZE),
                                              flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
                               for im in images]).transpose(0, 3, 1, 2)
            out = self.base.predict(warped)
            if outs is None:
                outs = out
            poses.append(apply_affine(out["poses_2d"], cv2.invertAffineTransform(affine)))
        return {**outs, "poses_2d": np.mean(poses, axis=0).astype(np.float32)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model-dir", type=Path, default=REPO / "models" / "default")
    parser.add_argument("--lsp", type=Path, default=REPO.parent / "shared" / "data" / "lspet")
    parser.add_argument("--include-ids", type=Path, default=REPO / "recipes" / "default" / "val_ids.json")
    args = parser.parse_args()
    base = OnnxPredictor(args.model_dir)
    if base.card["head"] != "hybrid":
        parser.error(f"{args.model_dir} is a {base.card['head']!r} model; this study needs the hybrid head")
    pool = load_pool([("lsp", args.lsp)], mirror=False)
    ids = read_id_list(args.include_ids)

    crop_sizes = {f"box {BOX_SCALE / s:.2f} x extent (s = {s})": ((s, dx, dy),) for s, dx, dy in CROP_SIZES}
    tables: dict[str, dict] = {}
    for title, rows in (("crop size: one variant per crop", crop_sizes),
                        ("crop position: the person off the crop's centre", CROP_POSITIONS),
                        ("test-time augmentation: variants averaged", AUGMENTATIONS)):
        tables[title] = {name: evaluate_pool(VariantPredictor(base, variants), pool, ids)
                         for name, variants in rows.items()}
        print(f"{base.name}: {title}\n{format_table(tables[title])}\n", flush=True)
    print(json.dumps({"model": base.name, "tables": tables}))


if __name__ == "__main__":
    main()
