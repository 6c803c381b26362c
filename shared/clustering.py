"""Pose classes: the pure-numpy half of clustering the oriented 3D poses (paper section 3).

The paper partitions the camera-oriented, torso-centred 3D poses into K
classes and trains a K-way classifier. A class is defined by its mean 3D pose:
the label of any pose (a training sample, or its mirror image under
augmentation) is the class whose mean 3D pose is nearest in the flattened
42-D space (Euclidean, mm). The mean 2D pose of the members is the 2D answer
of the class.

The k-means fit itself (k-means++ seeding, mini-batches for millions of
poses) needs scikit-learn and so lives in ``services/train/classes.py``;
docs/design.md keeps scikit-learn out of ``shared/``. What is here is what both
training and evaluation need: nearest-centre assignment, class means, and
dropping the classes that end up empty.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shared.errors import InvalidInputError, ShapeError
from shared.skeleton import EVAL_JOINTS, NUM_JOINTS, mirror_pose_3d

POSE_DIM = NUM_JOINTS * 3


@dataclass(frozen=True)
class PoseClasses:
    """K pose classes.

    means_3d: (K, 14, 3) float32 mm, camera frame, torso-centred: the class
        centres, the mean 3D pose of the members.
    means_2d: (K, 14, 2) float32 px in the 220x220 box: the mean 2D pose of
        the members.
    counts: (K,) int64, members per class (all >= 1).
    """

    means_3d: np.ndarray
    means_2d: np.ndarray
    counts: np.ndarray

    def __post_init__(self) -> None:
        k = len(self.counts)
        if self.means_3d.shape != (k, NUM_JOINTS, 3):
            raise ShapeError("means_3d", (k, NUM_JOINTS, 3), self.means_3d.shape)
        if self.means_2d.shape != (k, NUM_JOINTS, 2):
            raise ShapeError("means_2d", (k, NUM_JOINTS, 2), self.means_2d.shape)

    @property
    def num_classes(self) -> int:
        return len(self.counts)


def flatten_poses(poses_3d: np.ndarray) -> np.ndarray:
    """(N, 14, 3) mm -> (N, 42) float32 mm: the space the classes live in."""
    if poses_3d.ndim != 3 or poses_3d.shape[1:] != (NUM_JOINTS, 3):
        raise ShapeError("poses_3d", (None, NUM_JOINTS, 3), poses_3d.shape)
    return np.ascontiguousarray(poses_3d.reshape(len(poses_3d), POSE_DIM), dtype=np.float32)


def assign_nearest(points: np.ndarray, centres: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Index of the nearest centre of each point (squared Euclidean distance).

    points: (N, D); centres: (K, D), same unit. Returns (N,) int64. Works in
    chunks of points so that N x K distances never sit in memory at once
    (K = 5000 at paper scale). Ties go to the lowest index.
    """
    if points.ndim != 2 or centres.ndim != 2 or points.shape[1] != centres.shape[1]:
        raise ShapeError("points/centres", "(N, D) and (K, D)", (points.shape, centres.shape))
    if len(centres) == 0:
        raise InvalidInputError("no centres to assign to")
    c = np.asarray(centres, np.float64)
    c_sq = (c ** 2).sum(axis=1)
    out = np.empty(len(points), np.int64)
    for start in range(0, len(points), chunk):
        p = np.asarray(points[start:start + chunk], np.float64)
        # |p - c|^2 = |p|^2 - 2 p.c + |c|^2; |p|^2 does not change the argmin.
        out[start:start + chunk] = np.argmin(c_sq[None, :] - 2.0 * p @ c.T, axis=1)
    return out


def class_means(values: np.ndarray, labels: np.ndarray, num_classes: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean of the values of each class.

    values: (N, ...) any unit; labels: (N,) ints in [0, num_classes).
    Returns (means (num_classes, ...) float64, counts (num_classes,) int64);
    the mean of an empty class is NaN.
    """
    labels = np.asarray(labels)
    if labels.shape != (len(values),):
        raise ShapeError("labels", (len(values),), labels.shape)
    if len(labels) and (labels.min() < 0 or labels.max() >= num_classes):
        raise InvalidInputError(f"labels outside [0, {num_classes})")
    counts = np.bincount(labels, minlength=num_classes).astype(np.int64)
    flat = np.asarray(values, np.float64).reshape(len(values), -1)
    sums = np.zeros((num_classes, flat.shape[1]))
    np.add.at(sums, labels, flat)
    with np.errstate(invalid="ignore", divide="ignore"):
        means = sums / counts[:, None]
    return means.reshape((num_classes,) + values.shape[1:]), counts


def build_classes(poses_3d: np.ndarray, poses_2d: np.ndarray, centres: np.ndarray) -> PoseClasses:
    """Classes from k-means centres: assign every pose, drop empty classes, take means.

    poses_3d: (N, 14, 3) mm; poses_2d: (N, 14, 2) px (220 box); centres:
    (K, 42) mm, e.g. from k-means. Every pose goes to its nearest centre, the
    classes that receive no pose are dropped (so K may shrink: read
    ``num_classes``), and the class means are the member means. Class order
    follows the centres' order.
    """
    if poses_2d.shape != (len(poses_3d), NUM_JOINTS, 2):
        raise ShapeError("poses_2d", (len(poses_3d), NUM_JOINTS, 2), poses_2d.shape)
    labels = assign_nearest(flatten_poses(poses_3d), centres)
    means_3d, counts = class_means(poses_3d, labels, len(centres))
    means_2d, _ = class_means(poses_2d, labels, len(centres))
    kept = counts > 0
    return PoseClasses(means_3d[kept].astype(np.float32), means_2d[kept].astype(np.float32), counts[kept])


def mirror_classes(means_3d: np.ndarray) -> np.ndarray:
    """The class of each class's left/right mirror image.

    means_3d: (K, 14, 3) mm, the class-mean camera-frame 3D poses. The mirror
    of a pose negates x and swaps the left and right joints; its class is the
    one whose mean is nearest to the mirrored mean. Returns (K,) int64 in
    [0, K) (a class that is its own mirror maps to itself).
    """
    mirrored = mirror_pose_3d(np.asarray(means_3d, np.float64))
    return assign_nearest(flatten_poses(mirrored), flatten_poses(np.asarray(means_3d)))


def assign_classes(poses_3d: np.ndarray, classes: PoseClasses) -> np.ndarray:
    """The class of each pose: its nearest class-mean 3D pose.

    poses_3d: (N, 14, 3) mm. Returns (N,) int64 in [0, K).
    """
    return assign_nearest(flatten_poses(poses_3d), flatten_poses(classes.means_3d))


def _check_2d(poses_2d: np.ndarray, visible: np.ndarray, candidates_2d: np.ndarray, joints: Sequence[int]
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Validated (queries (N, J, 2), mask (N, J), counts (N,), candidates (M, J, 2)) over ``joints``."""
    if poses_2d.ndim != 3 or poses_2d.shape[1:] != (NUM_JOINTS, 2):
        raise ShapeError("poses_2d", (None, NUM_JOINTS, 2), poses_2d.shape)
    if visible.shape != poses_2d.shape[:2]:
        raise ShapeError("visible", poses_2d.shape[:2], visible.shape)
    if candidates_2d.ndim != 3 or candidates_2d.shape[1:] != (NUM_JOINTS, 2) or len(candidates_2d) == 0:
        raise ShapeError("candidates_2d", (None, NUM_JOINTS, 2), candidates_2d.shape)
    cols = list(joints)
    mask = np.asarray(visible, bool)[:, cols]
    counts = mask.sum(axis=1)
    if np.any(counts == 0):
        raise InvalidInputError(f"{int(np.sum(counts == 0))} queries have no visible joint to fit")
    return (np.asarray(poses_2d, np.float64)[:, cols], mask, counts,
            np.asarray(candidates_2d, np.float64)[:, cols])


def _fits(q: np.ndarray, mask: np.ndarray, counts: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(n, M) mean visible-joint distances of n queries to M candidates."""
    d = np.linalg.norm(q[:, None] - c[None], axis=-1)  # (n, M, J)
    return (d * mask[:, None]).sum(axis=-1) / counts[:, None]


def fit_2d(poses_2d: np.ndarray, visible: np.ndarray, candidates_2d: np.ndarray,
           joints: Sequence[int] = EVAL_JOINTS) -> np.ndarray:
    """How well each candidate 2D pose fits each query: (N, M) float64 px.

    poses_2d: (N, 14, 2) px; visible: (N, 14) bool; candidates_2d: (M, 14, 2)
    px, same frame. The fit is the mean Euclidean distance over the query's
    visible joints among ``joints`` (the evaluated 13 by default), as
    ``metrics.mean_visible_error`` scores a prediction. Raises
    InvalidInputError for a query with no visible joint among ``joints``.
    For many queries against many candidates use ``nearest_2d`` (chunked).
    """
    return _fits(*_check_2d(poses_2d, visible, candidates_2d, joints))


def nearest_2d(poses_2d: np.ndarray, visible: np.ndarray, candidates_2d: np.ndarray,
               joints: Sequence[int] = EVAL_JOINTS, max_elements: int = 1 << 22) -> tuple[np.ndarray, np.ndarray]:
    """The candidate 2D pose that fits each query best (the fit of ``fit_2d``).

    Returns (index (N,) int64, error (N,) float64 px); ties go to the lowest
    index. Queries go in chunks of about ``max_elements`` joint distances.
    """
    q, mask, counts, c = _check_2d(poses_2d, visible, candidates_2d, joints)
    index, error = np.empty(len(q), np.int64), np.empty(len(q))
    chunk = max(1, max_elements // (len(c) * q.shape[1]))
    for start in range(0, len(q), chunk):
        sl = slice(start, start + chunk)
        mean = _fits(q[sl], mask[sl], counts[sl], c)
        index[sl] = np.argmin(mean, axis=1)
        error[sl] = mean[np.arange(len(mean)), index[sl]]
    return index, error


def soft_class_targets(pose_2d: np.ndarray, visible: np.ndarray, classes: PoseClasses,
                       temperature_px: float) -> np.ndarray:
    """A distribution over the classes for an annotated 2D pose: softmax(-fit / temperature).

    pose_2d: (14, 2) px in the 220 box; visible: (14,) bool; the fit is
    ``fit_2d`` to each class's mean 2D pose (px). Returns (K,) float32
    summing to 1: classes whose 2D answer fits nearly as well as the best
    share the target, instead of one of them taking it all.
    """
    if temperature_px <= 0:
        raise InvalidInputError(f"temperature must be > 0 px, got {temperature_px}")
    fits = fit_2d(pose_2d[None], np.asarray(visible)[None], classes.means_2d)[0]
    weights = np.exp(-(fits - fits.min()) / temperature_px)
    return (weights / weights.sum()).astype(np.float32)


def assign_classes_2d(poses_2d: np.ndarray, visible: np.ndarray, classes: PoseClasses
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The class whose mean 2D pose (its 2D answer) fits each annotated 2D pose best.

    poses_2d: (N, 14, 2) px in the 220 box; visible: (N, 14) bool. Returns
    (labels (N,) int64 in [0, K), error (N,) px): the 2D error that
    answering the class would score (``nearest_2d``).
    """
    return nearest_2d(poses_2d, visible, classes.means_2d)
