"""Build the in-repo sample set and the held-out validation id list from ../shared/data.

Run once by the maintainers (the outputs are committed):
    .venv/bin/python -m scripts.make_sample_data

- recipes/default/val_ids.json: 500 LSPET image ids held out of every synthesis
  pool, the real validation set of the default model (issue: default model).
- data/sample/lspet-sample/: 300 other LSPET images (renumbered im00001..)
  with their joints.mat in the LSPET layout (14, 3, N), 1 = visible, and
  origin.json mapping each new name to its original LSPET id.
- data/sample/cmu/: a few CMU BVH clips of both rigs.
- data/sample/crops/: a few validation images (never in any pool) for the demo.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import scipy.io

from shared.camera import crop_to_box, normalisation_box

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
OUT = REPO / "data" / "sample"
NUM_VAL, NUM_SAMPLE, SEED = 500, 300, 2016
BVH = ["walk/02_01.bvh", "walk/07_06.bvh", "walk/08_01.bvh", "walk/16_22.bvh", "walk/35_03.bvh",
       "iclone/002/002_01.bvh", "iclone/003/003_01.bvh"]


def main() -> None:
    joints = scipy.io.loadmat(DATA / "lspet" / "joints.mat")["joints"]  # (14, 3, 10000)
    found = [k for k in range(joints.shape[2]) if (DATA / "lspet" / "images" / f"im{k + 1:05d}.jpg").exists()]
    # Keep images whose person is mostly annotated: a box needs joints, and the
    # 2D error is averaged over visible ones.
    usable = [k for k in found if joints[:, 2, k].sum() >= 10]
    rng = np.random.default_rng(SEED)
    order = rng.permutation(len(usable))
    val = sorted(usable[i] for i in order[:NUM_VAL])
    sample = sorted(usable[i] for i in order[NUM_VAL:NUM_VAL + NUM_SAMPLE])

    (REPO / "recipes" / "default").mkdir(parents=True, exist_ok=True)
    (REPO / "recipes" / "default" / "val_ids.json").write_text(
        json.dumps({"source": "lspet", "seed": SEED, "rule": "LSPET images present with >= 10 visible joints",
                    "ids": [f"lspet/im{k + 1:05d}" for k in val]}, indent=1) + "\n")

    lsp = OUT / "lspet-sample"
    shutil.rmtree(OUT, ignore_errors=True)
    (lsp / "images").mkdir(parents=True)
    origin = {}
    for new, k in enumerate(sample):
        name = f"im{new + 1:05d}"
        shutil.copy(DATA / "lspet" / "images" / f"im{k + 1:05d}.jpg", lsp / "images" / f"{name}.jpg")
        origin[name] = f"lspet/im{k + 1:05d}"
    scipy.io.savemat(lsp / "joints.mat", {"joints": joints[:, :, sample]}, do_compression=True)
    (lsp / "origin.json").write_text(json.dumps(origin, indent=1) + "\n")

    for rel in BVH:
        dst = OUT / "cmu" / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(DATA / "cmu" / rel, dst)

    # Demo crops: validation people cut out with the normalisation box (docs/design.md),
    # so that /estimate can take them as they are (pad=1).
    crops = OUT / "crops"
    crops.mkdir()
    for k in val[:4]:
        image = cv2.imread(str(DATA / "lspet" / "images" / f"im{k + 1:05d}.jpg"))
        visible = joints[:, 2, k] > 0
        box = normalisation_box(joints[:, :2, k], visible)
        cv2.imwrite(str(crops / f"lspet-im{k + 1:05d}.jpg"), crop_to_box(image, *box))
    print(f"validation {len(val)} ids, sample {len(sample)} images, {len(BVH)} BVH clips, 4 crops")


if __name__ == "__main__":
    main()
