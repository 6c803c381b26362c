"""3D pose errors of ranked hypotheses: three alignments, best of k, rank, joint groups, bones, pairs.

Pure numpy, arrays in and arrays out. Conventions:
- Poses are (..., 14, 3) mm in the LSP-14 order, in the camera frame of
  DESIGN.md; the model answers them torso-centred (the mean of both hips and
  both shoulders at the origin), as the synthetic labels are.
- Every error here is over all 14 joints (``ALL_JOINTS``), the neck included.
- Three errors per joint (``ALIGNMENTS``):
  ``mpjpe_pelvis``: both poses moved so that their pelvis (the mean of the
  two hips) is at the origin; ``mpjpe_torso``: as answered (both poses
  torso-centred); ``pa_mpjpe``: the answer aligned to the truth by the
  similarity transform (scale, rotation, translation) fitted on the 14 joints
  (``metrics.procrustes_align``).
- Hypotheses come in rank order along axis 1: (N, T, 14, 3). "Top-1" is rank
  1; "best of k" is, per sample and per alignment, the hypothesis among the
  first k with the smallest mean error (an oracle: it needs the truth).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from shared.errors import ShapeError
from shared.metrics import apply_procrustes, procrustes_align, procrustes_fit
from shared.skeleton import JOINT_GROUPS, JOINT_INDEX, NUM_JOINTS

#: Every joint: the 3D errors are averaged over the 14.
ALL_JOINTS: tuple[int, ...] = tuple(range(NUM_JOINTS))
#: The pelvis is the mean of these two.
PELVIS_JOINTS: tuple[int, ...] = (JOINT_INDEX["r_hip"], JOINT_INDEX["l_hip"])
#: The alignments of a 3D error, in table order.
ALIGNMENTS: tuple[str, ...] = ("pa_mpjpe", "mpjpe_pelvis", "mpjpe_torso")
#: The joint groups of a 3D error: the paper's Table 4 groups plus the neck.
GROUPS_3D: dict[str, tuple[int, ...]] = {**JOINT_GROUPS, "neck": (JOINT_INDEX["neck"],)}

#: Body segments whose lengths are compared, each with its joint pairs (both sides pooled).
SEGMENTS: dict[str, tuple[tuple[int, int], ...]] = {
    name: tuple((JOINT_INDEX[a], JOINT_INDEX[b]) for a, b in pairs) for name, pairs in (
        ("shin", (("r_ankle", "r_knee"), ("l_ankle", "l_knee"))),
        ("thigh", (("r_knee", "r_hip"), ("l_knee", "l_hip"))),
        ("hip_width", (("r_hip", "l_hip"),)),
        ("flank", (("r_hip", "r_shoulder"), ("l_hip", "l_shoulder"))),
        ("shoulder_width", (("r_shoulder", "l_shoulder"),)),
        ("upper_arm", (("r_shoulder", "r_elbow"), ("l_shoulder", "l_elbow"))),
        ("forearm", (("r_elbow", "r_wrist"), ("l_elbow", "l_wrist"))),
        ("neck_to_head", (("neck", "head_top"),)),
    )
}


def _check_hypotheses(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if gt.ndim != 3 or gt.shape[1:] != (NUM_JOINTS, 3):
        raise ShapeError("gt", ("N", NUM_JOINTS, 3), gt.shape)
    if pred.ndim != 4 or pred.shape[0] != gt.shape[0] or pred.shape[2:] != (NUM_JOINTS, 3) or pred.shape[1] < 1:
        raise ShapeError("pred", (gt.shape[0], "T >= 1", NUM_JOINTS, 3), pred.shape)
    return pred, gt


def pelvis_centred(poses: np.ndarray) -> np.ndarray:
    """Poses moved so that the mean of their two hips is at the origin.

    poses: (..., 14, 3) mm. Returns (..., 14, 3) float64 mm.
    """
    poses = np.asarray(poses, np.float64)
    return poses - poses[..., list(PELVIS_JOINTS), :].mean(axis=-2, keepdims=True)


def joint_errors_3d(pred: np.ndarray, gt: np.ndarray) -> dict[str, np.ndarray]:
    """Per-joint errors of each hypothesis under each of ``ALIGNMENTS``.

    pred: (N, T, 14, 3) mm, T hypotheses in rank order; gt: (N, 14, 3) mm.
    Returns {alignment: (N, T, 14) mm}.
    """
    pred, gt = _check_hypotheses(pred, gt)
    truth = np.broadcast_to(gt[:, None], pred.shape)
    return {"pa_mpjpe": np.linalg.norm(procrustes_align(pred, truth) - truth, axis=-1),
            "mpjpe_pelvis": np.linalg.norm(pelvis_centred(pred) - pelvis_centred(truth), axis=-1),
            "mpjpe_torso": np.linalg.norm(pred - truth, axis=-1)}


def best_of(per_hypothesis: np.ndarray, k: int | None = None) -> np.ndarray:
    """Per sample, the index of the hypothesis among the first k with the smallest error.

    per_hypothesis: (N, T) mm (NaN counts as worst). k: None for all T.
    Returns (N,) int in [0, min(k, T)); ties go to the better rank.
    """
    if per_hypothesis.ndim != 2 or per_hypothesis.shape[1] == 0:
        raise ShapeError("per_hypothesis", "(N, T) with T >= 1", per_hypothesis.shape)
    sub = per_hypothesis[:, : (k or per_hypothesis.shape[1])]
    return np.argmin(np.where(np.isnan(sub), np.inf, sub), axis=1)


def pick(values: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """values (N, T, ...) at the hypothesis ``chosen`` (N,) of each sample -> (N, ...)."""
    return values[np.arange(len(chosen)), chosen]


def group_means(per_joint: np.ndarray) -> dict[str, float]:
    """The mean of an (N, 14) per-joint error per ``GROUPS_3D`` group, then over all 14 joints ("all")."""
    table = {name: float(per_joint[:, list(joints)].mean()) for name, joints in GROUPS_3D.items()}
    table["all"] = float(per_joint.mean())
    return table


def error_by_rank(per_hypothesis: np.ndarray, ranks: int = 5) -> list[float]:
    """The mean error of the hypotheses at ranks 1..min(ranks, T): per_hypothesis (N, T) -> list of floats."""
    return [float(v) for v in per_hypothesis[:, :ranks].mean(axis=0)]


def segment_lengths(poses: np.ndarray) -> dict[str, np.ndarray]:
    """The length of each ``SEGMENTS`` segment: poses (..., 14, 3) mm -> {name: (..., sides) mm}."""
    poses = np.asarray(poses, np.float64)
    return {name: np.stack([np.linalg.norm(poses[..., a, :] - poses[..., b, :], axis=-1) for a, b in pairs], -1)
            for name, pairs in SEGMENTS.items()}


def median_segment_lengths(poses: np.ndarray) -> dict[str, float]:
    """The median length of each segment over poses (N, 14, 3) mm and the segment's sides -> {name: mm}."""
    return {name: float(np.median(lengths)) for name, lengths in segment_lengths(poses).items()}


#: The camera axes a global rotation is split along (``rotation_angles``): the image's vertical axis (y),
#: its horizontal axis (x) and the optical axis (z).
ROTATION_AXES: tuple[str, ...] = ("yaw", "pitch", "roll")


def rotation_angles(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) proper rotations in the camera frame -> (..., 4) degrees: (yaw, pitch, roll) with
    R = Ry(yaw) Rx(pitch) Rz(roll) (pitch in [-90, 90]), then the whole angle of R (0 to 180)."""
    rot = np.asarray(rot, np.float64)
    yaw = np.arctan2(rot[..., 0, 2], rot[..., 2, 2])
    pitch = np.arcsin(np.clip(-rot[..., 1, 2], -1.0, 1.0))
    roll = np.arctan2(rot[..., 1, 0], rot[..., 1, 1])
    whole = np.arccos(np.clip((np.trace(rot, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0))
    return np.degrees(np.stack([yaw, pitch, roll, whole], axis=-1))


def global_rotation(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """How far answers are turned from the truth as a whole, and the error that is left without that.

    pred, gt: (N, 14, 3) mm. Each answer is fitted to its truth by the rigid
    transform of least squares (rotation and translation, no scale:
    ``metrics.procrustes_fit``). Returns {"mpjpe_rigid": the mean joint error
    after that fit (mm), then for each of ``ROTATION_AXES`` and "whole" the
    median of the fitted rotation's absolute angle (degrees,
    ``rotation_angles``)}. The pelvis-centred MPJPE less "mpjpe_rigid" is what
    the answers' orientation costs.
    """
    pred, gt = _check_hypotheses(np.asarray(pred)[:, None], gt)
    pred = pred[:, 0]
    fit = procrustes_fit(pred, gt, with_scale=False)
    rigid = np.linalg.norm(apply_procrustes(pred, fit) - gt, axis=-1).mean()
    angles = np.median(np.abs(rotation_angles(fit[1])), axis=0)
    return {"mpjpe_rigid": float(rigid), **{k: float(v) for k, v in zip((*ROTATION_AXES, "whole"), angles)}}


def paired_comparison(errors: np.ndarray, baseline: np.ndarray) -> dict[str, float]:
    """An answer against a baseline, sample by sample (lower is better).

    errors, baseline: (N,) mm on the same samples. Returns {"n",
    "mean_difference": mean of errors - baseline (negative: the answer is
    better), "standard_error": of that mean (sample std, ddof 1, over sqrt N;
    NaN for N < 2), "share_won": the share of samples where the answer's
    error is strictly smaller}.
    """
    errors, baseline = np.asarray(errors, np.float64), np.asarray(baseline, np.float64)
    if errors.ndim != 1 or errors.shape != baseline.shape or not len(errors):
        raise ShapeError("errors/baseline", "(N,) each, N >= 1", (errors.shape, baseline.shape))
    diff = errors - baseline
    n = len(diff)
    se = float(diff.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan")
    return {"n": n, "mean_difference": float(diff.mean()), "standard_error": se,
            "share_won": float(np.mean(errors < baseline))}


def summarise_hypotheses(pred: np.ndarray, gt: np.ndarray, ks: Sequence[int] = (5,), ranks: int = 5) -> dict:
    """Every 3D figure of ranked hypotheses against the truth.

    pred: (N, T, 14, 3) mm in rank order; gt: (N, 14, 3) mm. ks: the "best of
    k" oracles besides best of all T. Returns {"samples": N, "k": T, then per
    alignment {"top1", "best_of_<k>"..., "best_of_all": group_means,
    "by_rank": error_by_rank, "best_rank": the mean rank (1-based) of the best
    of all T}, and "segments_mm": {"truth", "top1", "best_of_<k>"...,
    "best_of_all": median_segment_lengths}, the best hypotheses chosen by
    PA-MPJPE}.
    """
    pred, gt = _check_hypotheses(pred, gt)
    t = pred.shape[1]
    choices = {f"best_of_{k}": k for k in ks if k < t} | {"best_of_all": t}
    out: dict = {"samples": len(gt), "k": t}
    chosen_pa: dict[str, np.ndarray] = {}
    for name, per_joint in joint_errors_3d(pred, gt).items():
        per_hyp = per_joint.mean(axis=-1)
        table = {"top1": group_means(per_joint[:, 0])}
        for label, k in choices.items():
            chosen = best_of(per_hyp, k)
            table[label] = group_means(pick(per_joint, chosen))
            if name == "pa_mpjpe":
                chosen_pa[label] = chosen
        table["by_rank"] = error_by_rank(per_hyp, ranks)
        table["best_rank"] = float(best_of(per_hyp).mean() + 1)
        out[name] = table
    out["segments_mm"] = {"truth": median_segment_lengths(gt), "top1": median_segment_lengths(pred[:, 0]),
                          **{label: median_segment_lengths(pick(pred, c)) for label, c in chosen_pa.items()}}
    return out


def per_sample_errors(pred: np.ndarray, gt: np.ndarray) -> dict[str, np.ndarray]:
    """The top-1 error of each sample under each alignment: pred (N, T, 14, 3), gt (N, 14, 3) mm ->
    {alignment: (N,) mm} (the input of ``paired_comparison``)."""
    return {name: e[:, 0].mean(axis=-1) for name, e in joint_errors_3d(pred[:, :1], gt).items()}
