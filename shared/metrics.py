"""Pose error metrics: MPJPE, PA-MPJPE, visibility-masked 2D error, groups, best-of-k, side swaps, profiles.

Pure numpy, arrays in and arrays out. Conventions (docs/design.md):
- 3D errors are in millimetres, 2D errors in pixels of the 220x220
  normalisation box.
- Errors are averaged over ``skeleton.EVAL_JOINTS`` (the 13 joints the paper
  evaluates: all but the neck) unless a caller passes other joints.
- A 2D mean is taken over the *visible* (sample, joint) pairs, so a person
  with 10 visible joints weighs less than one with 13. Per-joint 2D error
  arrays carry NaN where a joint is not visible.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from shared.errors import ShapeError
from shared.skeleton import EVAL_JOINTS, JOINT_GROUPS, NUM_JOINTS, SIDE_GROUPS, swap_sides


def _check_pair(pred: np.ndarray, gt: np.ndarray, dim: int) -> None:
    if gt.ndim < 2 or gt.shape[-2:] != (NUM_JOINTS, dim):
        raise ShapeError("gt", f"(..., {NUM_JOINTS}, {dim})", gt.shape)
    if pred.shape != gt.shape:
        raise ShapeError("pred", gt.shape, pred.shape)


def joint_distances(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Euclidean distance per joint.

    pred, gt: (..., 14, D) in one unit (D = 2 or 3). Returns (..., 14).
    """
    _check_pair(pred, gt, gt.shape[-1])
    return np.linalg.norm(np.asarray(pred, np.float64) - np.asarray(gt, np.float64), axis=-1)


def mpjpe(pred: np.ndarray, gt: np.ndarray, joints: Sequence[int] = EVAL_JOINTS) -> np.ndarray:
    """Mean per-joint position error of each pose.

    pred, gt: (..., 14, 3) mm. Returns (...) mm, the mean over ``joints``.
    """
    _check_pair(pred, gt, 3)
    return joint_distances(pred, gt)[..., list(joints)].mean(axis=-1)


def procrustes_fit(pred: np.ndarray, gt: np.ndarray, with_scale: bool = True
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The similarity (or, without ``with_scale``, rigid) transform that best maps each predicted point set
    onto its ground truth (Umeyama 1991).

    pred, gt: (..., J, 3). Returns (scale (...), rot (..., 3, 3) a proper rotation (det = +1), mu_pred
    (..., 1, 3), mu_gt (..., 1, 3)): ``scale * (pred - mu_pred) @ rot.T + mu_gt`` minimises
    sum_j |s R pred_j + t - gt_j|^2, with s fixed at 1 without ``with_scale``.
    """
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    mu_p = pred.mean(axis=-2, keepdims=True)
    mu_g = gt.mean(axis=-2, keepdims=True)
    p, g = pred - mu_p, gt - mu_g
    # Cross-covariance H = p^T g; R = V diag(1, 1, d) U^T with H = U S V^T.
    h = np.swapaxes(p, -1, -2) @ g
    u, s, vt = np.linalg.svd(h)
    v = np.swapaxes(vt, -1, -2)
    d = np.sign(np.linalg.det(v @ np.swapaxes(u, -1, -2)))
    # A reflection is not a pose: flip the weakest axis instead (det = +1).
    d = np.where(d == 0, 1.0, d)
    fix = np.ones(s.shape)
    fix[..., -1] = d
    rot = v @ (fix[..., :, None] * np.swapaxes(u, -1, -2))
    if not with_scale:
        return np.ones(s.shape[:-1]), rot, mu_p, mu_g
    var_p = (p ** 2).sum(axis=(-2, -1))
    return (s * fix).sum(axis=-1) / np.where(var_p > 0, var_p, 1.0), rot, mu_p, mu_g


def procrustes_align(pred: np.ndarray, gt: np.ndarray, with_scale: bool = True) -> np.ndarray:
    """Align each predicted point set to its ground truth by a similarity transform (``procrustes_fit``;
    a rigid one, rotation and translation, without ``with_scale``).

    pred, gt: (..., J, 3). Returns pred (..., J, 3) after the scale s, rotation
    R (a proper rotation, det = +1) and translation t that minimise
    sum_j |s R pred_j + t - gt_j|^2.
    """
    return apply_procrustes(pred, procrustes_fit(pred, gt, with_scale))


def apply_procrustes(pred: np.ndarray, fit: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """pred (..., J, 3) moved by a ``procrustes_fit`` of it: s R (pred - mu_pred) + mu_gt, (..., J, 3)."""
    scale, rot, mu_p, mu_g = fit
    return scale[..., None, None] * ((np.asarray(pred, np.float64) - mu_p) @ np.swapaxes(rot, -1, -2)) + mu_g


def pa_mpjpe(pred: np.ndarray, gt: np.ndarray, joints: Sequence[int] = EVAL_JOINTS) -> np.ndarray:
    """MPJPE after similarity Procrustes alignment (scale, rotation, translation).

    pred, gt: (..., 14, 3) mm. The alignment is fitted on ``joints`` and the
    error averaged over them. Returns (...) mm.
    """
    _check_pair(pred, gt, 3)
    idx = list(joints)
    aligned = procrustes_align(pred[..., idx, :], gt[..., idx, :])
    return np.linalg.norm(aligned - np.asarray(gt, np.float64)[..., idx, :], axis=-1).mean(axis=-1)


def pose_2d_error(pred: np.ndarray, gt: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """Per-joint 2D error with occluded joints masked out.

    pred, gt: (..., 14, 2) px; visible: (..., 14) bool. Returns (..., 14) px,
    NaN where the joint is not visible.
    """
    _check_pair(pred, gt, 2)
    visible = np.asarray(visible, bool)
    if visible.shape != gt.shape[:-1]:
        raise ShapeError("visible", gt.shape[:-1], visible.shape)
    return np.where(visible, joint_distances(pred, gt), np.nan)


def side_swap_gain(pred: np.ndarray, gt: np.ndarray, visible: np.ndarray, group: str) -> np.ndarray:
    """How much closer an answer lies to the annotation with one limb group's sides swapped.

    pred, gt: (N, 14, 2) px; visible: (N, 14) bool; group: a ``SIDE_GROUPS``
    name. Over the group's joints visible on both sides: the mean error
    against the annotation minus the mean error against it swapped
    (``swap_sides``). Returns (N,) px; positive where the swap fits better, 0
    where no joint of the group is visible on both sides.
    """
    visible = np.asarray(visible, bool)
    both = visible & swap_sides(visible, group, axis=-1)
    joints = list(SIDE_GROUPS[group])
    gain = (pose_2d_error(pred, gt, both) - pose_2d_error(pred, swap_sides(gt, group), both))[:, joints]
    n = np.count_nonzero(~np.isnan(gain), axis=1)
    return np.where(n > 0, np.nansum(gain, axis=1) / np.maximum(n, 1), 0.0)


def sides_oracle_error(pred: np.ndarray, gt: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """Per-joint 2D error once each answer's sides are set right by the annotation.

    pred, gt: (N, 14, 2) px; visible: (N, 14) bool. For each ``SIDE_GROUPS``
    group in turn, an answer's sides of that group are swapped where
    ``side_swap_gain`` finds the swap closer to the annotation. Returns (N, 14)
    px, NaN where not visible: the error that would be left if no left/right
    confusion counted, the answer's or the annotation's.
    """
    chosen = np.array(pred, np.float64)
    for group in SIDE_GROUPS:
        swap = side_swap_gain(chosen, gt, visible, group) > 0
        chosen[swap] = swap_sides(chosen[swap], group)
    return pose_2d_error(chosen, gt, visible)


#: The 2D error (px) over which ``error_profile`` counts a joint as lost rather than off.
GROSS_ERROR_PX = 40.0


def error_profile(errors: np.ndarray, joints: Sequence[int] = EVAL_JOINTS,
                  gross_px: float = GROSS_ERROR_PX) -> dict[str, float]:
    """How a NaN-masked (N, 14) per-joint error is spread over the visible pairs among ``joints``.

    Returns {"median", "p90"} px, "gross_share": the share of the pairs off by
    over ``gross_px``, and "gross_error_share": their share of the summed
    error (NaN throughout when no pair is visible).
    """
    sel = np.asarray(errors, np.float64)[..., list(joints)]
    sel = sel[~np.isnan(sel)]
    if not sel.size:
        return dict.fromkeys(("median", "p90", "gross_share", "gross_error_share"), float("nan"))
    gross = sel > gross_px
    total = sel.sum()
    return {"median": float(np.median(sel)), "p90": float(np.percentile(sel, 90)),
            "gross_share": float(gross.mean()), "gross_error_share": float(sel[gross].sum() / total) if total else 0.0}


def mean_visible_error(errors: np.ndarray, joints: Sequence[int] = EVAL_JOINTS) -> float:
    """Mean of a NaN-masked (N, 14) per-joint error over the visible pairs among ``joints``.

    Returns NaN when no such pair is visible.
    """
    sel = errors[..., list(joints)]
    n = np.count_nonzero(~np.isnan(sel))
    return float(np.nansum(sel) / n) if n else float("nan")


def group_errors(errors: np.ndarray) -> dict[str, float]:
    """The paper's Table 4 breakdown of a NaN-masked (N, 14) per-joint error.

    Returns {"feet", "knees", "hips", "hands", "elbows", "shoulders", "head",
    "all"}: the mean over the visible pairs of each group (in the table's
    column order), then over all ``EVAL_JOINTS``.
    """
    table = {group: mean_visible_error(errors, joints) for group, joints in JOINT_GROUPS.items()}
    table["all"] = mean_visible_error(errors)
    return table


def best_of_k(per_hypothesis: np.ndarray, k: int | None = None) -> np.ndarray:
    """The oracle choice among the first k hypotheses of each sample.

    per_hypothesis: (N, T) error of each sample's hypotheses, in rank order
    (NaN counts as worst). Returns (N,) int, the index in [0, min(k, T)) of
    the hypothesis with the smallest error.
    """
    if per_hypothesis.ndim != 2 or per_hypothesis.shape[1] == 0:
        raise ShapeError("per_hypothesis", "(N, T) with T >= 1", per_hypothesis.shape)
    sub = per_hypothesis[:, : (k or per_hypothesis.shape[1])]
    return np.argmin(np.where(np.isnan(sub), np.inf, sub), axis=1)
