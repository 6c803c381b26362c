"""Fit the K pose classes with mini-batch k-means, and store them next to a run.

Paper section 3: the oriented (camera frame, torso-centred) 3D poses are
clustered into K classes (K = 5000 at paper scale) in the flattened 42-D space
(mm). This module is the scikit-learn half; ``shared.clustering`` holds the
numpy half (assignment, class means, empty classes).

Choices where the paper is silent:
- k-means++ seeding, then scikit-learn's ``MiniBatchKMeans`` so that millions
  of poses fit in minutes.
- Empty clusters: mini-batch k-means re-seeds centres that receive too few
  points during the fit (``reassignment_ratio``). After the fit every pose is
  assigned to its nearest centre once more and classes left with no member are
  dropped; the final K (``PoseClasses.num_classes``) is what the model card
  reports, and it may be below the requested K.
- The class centres are then the member means, i.e. one final Lloyd step.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from sklearn.cluster import MiniBatchKMeans

from shared.clustering import PoseClasses, build_classes, flatten_poses
from shared.errors import DataSourceError, InvalidInputError


def fit_pose_classes(poses_3d: np.ndarray, poses_2d: np.ndarray, num_classes: int, seed: int = 0,
                     batch_size: int = 4096, max_iter: int = 100) -> PoseClasses:
    """Cluster oriented 3D poses into at most ``num_classes`` classes.

    poses_3d: (N, 14, 3) mm, camera frame, torso-centred; poses_2d: (N, 14, 2)
    px in the 220 box (used for the class-mean 2D poses only). Raises
    InvalidInputError when num_classes < 1 or exceeds the number of poses.
    """
    n = len(poses_3d)
    if num_classes < 1:
        raise InvalidInputError(f"K must be >= 1, got {num_classes}")
    if num_classes > n:
        raise InvalidInputError(
            f"K = {num_classes} pose classes but only {n} training poses: lower K or add data",
            num_classes=num_classes, num_poses=n)
    points = flatten_poses(poses_3d)
    kmeans = MiniBatchKMeans(
        n_clusters=num_classes, init="k-means++", batch_size=min(batch_size, n), max_iter=max_iter,
        # k-means++ on all N poses is quadratic-ish; seed from a sample of them.
        init_size=min(n, max(3 * num_classes, 3 * batch_size)),
        n_init=3, random_state=seed, compute_labels=False,
    )
    kmeans.fit(points)
    return build_classes(poses_3d, poses_2d, kmeans.cluster_centers_)


def save_classes(path: str | os.PathLike, classes: PoseClasses) -> None:
    """Write the classes to an ``.npz`` file (means_3d, means_2d, counts)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, means_3d=classes.means_3d, means_2d=classes.means_2d, counts=classes.counts)


def load_classes(path: str | os.PathLike) -> PoseClasses:
    """Read classes written by ``save_classes``; DataSourceError when unreadable."""
    try:
        with np.load(path) as f:
            return PoseClasses(f["means_3d"], f["means_2d"], f["counts"])
    except (OSError, KeyError, ValueError) as e:
        raise DataSourceError(str(path), f"not a pose-class file: {e}") from e
