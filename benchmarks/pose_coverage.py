"""How close can K pose classes get to real poses? A geometry-only floor, to choose K and the views.

    python -m benchmarks.pose_coverage [--views 60] [--k 500 1000 2000 4000]

For the default recipe's MoCap library and its 1,200 poses (recipes/default/config.json),
it draws views as synthesis does (``--views`` of them per pose), rolls their cameras
as training does (``services.train.data.draw_rolls``: none, or the recipe's roll),
fits K classes as training does, and scores each held-out LSPET photo's annotated
2D pose (recipes/default/val_ids.json, in the normalisation box) against:

- the nearest synthetic 2D pose of all (the floor of any method that answers a
  MoCap view), and
- the nearest class-mean 2D pose (the floor of a K-class classifier's top-1 answer,
  were it to pick the best class every time).

No image is made or read: only poses. Needs ../shared/data.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from services.train.augment import Augment, draw_rolls
from services.train.classes import fit_pose_classes
from shared.annotations import read_lsp_annotations
from shared.camera import apply_affine, box_to_crop_affine, normalisation_box, roll_view, sample_views, view_pose
from shared.clustering import nearest_2d
from shared.mocap import build_library
from shared.sources import read_id_list
from shared.synthesis import select_poses


REPO = Path(__file__).resolve().parents[1]

def real_poses(lsp: Path, ids: set[str]) -> tuple[np.ndarray, np.ndarray]:
    """The held-out photos' annotated 2D poses in their normalisation box: ((N, 14, 2) px, (N, 14) bool)."""
    ann = read_lsp_annotations(lsp)
    poses, visible = [], []
    for pid, pose, vis in zip(ann.ids, ann.poses, ann.visible):
        if pid in ids and vis.sum() >= 2:
            poses.append(apply_affine(pose, box_to_crop_affine(*normalisation_box(pose, vis))))
            visible.append(vis)
    return np.array(poses), np.array(visible)


def synthetic_views(library: np.ndarray, num_poses: int, views: int, seed: int, aug: Augment
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Views drawn as ``synthesis.iter_samples`` draws them, rolled as training rolls them."""
    chosen = select_poses(len(library), num_poses, seed)
    rolls = draw_rolls(aug, np.random.default_rng([seed, 3]), num_poses * views)
    p3, p2 = [], []
    for n in range(num_poses * views):
        azimuth, elevation, distance = (float(x[0]) for x in sample_views(np.random.default_rng([seed, n]), 1))
        pose_3d, pose_2d, _ = view_pose(np.asarray(library[chosen[n // views]], np.float64), azimuth, elevation,
                                        distance)
        if rolls[n] != 0:
            pose_2d, pose_3d, _ = roll_view(pose_2d, pose_3d, float(rolls[n]))
        p3.append(pose_3d)
        p2.append(pose_2d)
    return np.array(p3, np.float32), np.array(p2, np.float32)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=60, help="views per pose (synthesis uses 180)")
    parser.add_argument("--k", type=int, nargs="+", default=[500, 1000, 2000, 4000])
    args = parser.parse_args(argv)
    cfg = json.loads((REPO / "recipes" / "default" / "config.json").read_text())
    data = (REPO / cfg["data"]).resolve()
    t0 = time.perf_counter()
    library = build_library([(f, data / p) for f, _, p in (s.partition(":") for s in cfg["synthesis"]["mocap"])])
    gt, visible = real_poses(data / "lspet", read_id_list(REPO / cfg["synthesis"]["exclude_ids"]))
    s, f = cfg["synthesis"], cfg["fit"]
    print(f"# {len(gt)} held-out LSPET poses; {s['num_poses']} MoCap poses x {args.views} views "
          f"(library {len(library.poses)}); px in the 220 box over the visible evaluated joints")
    print(f"{'camera roll':<36}{'nearest view':>13}" + "".join(f"{'K=' + str(k):>9}" for k in args.k))
    for name, aug in (("none (the paper's views)", Augment()),
                      (f"recipe: {f['roll_prob']:.0%} any, else +-{f['tilt_deg']:.0f} deg",
                       Augment(roll_prob=f["roll_prob"], tilt_deg=f["tilt_deg"]))):
        p3, p2 = synthetic_views(library.poses, s["num_poses"], args.views, s["seed"], aug)
        row = f"{name:<36}{nearest_2d(gt, visible, p2)[1].mean():>13.1f}"
        for k in args.k:
            classes = fit_pose_classes(p3, p2, k, seed=0)
            row += f"{nearest_2d(gt, visible, classes.means_2d)[1].mean():>9.1f}"
        print(row, flush=True)
    print(f"# {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
