"""The annotation filters of the 2D pool: which annotated people are not worth searching, and why.

``annotation_faults`` names, per entry, the first rule of ``FILTER_RULES`` it
fails; ``shared.sources.load_pool`` drops those entries and counts them.
Poses are (N, 14, 2) px in the image frame, ``visible`` (N, 14) bool.
"""

from __future__ import annotations

import numpy as np

from shared.errors import ShapeError
from shared.skeleton import JOINT_INDEX, NUM_JOINTS

#: An entry needs this many visible joints (of 14) to be worth searching.
MIN_VISIBLE_JOINTS = 6
#: The visible joints' bounding box must have a longer side of at least this (px).
MIN_POSE_SIZE_PX = 24.0
#: A visible joint may lie this far outside the image (px, or the fraction of
#: the image's longer side, whichever is larger) before the entry is rejected:
#: annotators click a little past the border for joints at the edge.
OUTSIDE_TOLERANCE_PX = 4.0
OUTSIDE_TOLERANCE_FRAC = 0.02
#: Left/right crossing test: both the shoulder line and the hip line must
#: stick out of the torso axis by at least this fraction of the torso length,
#: on opposite sides, for the torso to count as crossed. Checked on LSPET by
#: eye: at 0.25 it flags 166 of the 9000 images, nearly all plain bow-tie
#: torsos; 0.15 would flag 264, the extra ones mostly near-profile views where
#: the labels are ambiguous rather than plainly wrong.
LR_CROSS_MIN_WIDTH = 0.25

#: Filter rules in the order they are applied; an entry is counted under the
#: first rule it fails (stats key ``"<source>/filtered_<rule>"``).
FILTER_RULES = ("non_finite", "too_few_visible", "degenerate_size", "lr_swap", "outside_image")

_R_SHOULDER, _L_SHOULDER = JOINT_INDEX["r_shoulder"], JOINT_INDEX["l_shoulder"]
_R_HIP, _L_HIP = JOINT_INDEX["r_hip"], JOINT_INDEX["l_hip"]


def find_crossed_torsos(poses: np.ndarray, visible: np.ndarray,
                        min_width: float = LR_CROSS_MIN_WIDTH) -> np.ndarray:
    """Flag torsos whose left/right labels cross between shoulders and hips.

    poses: (N, 14, 2) px; visible: (N, 14) bool. Returns (N,) bool.

    With the torso axis a = shoulder midpoint - hip midpoint (length L), the
    signed width of the shoulders is w_s = cross(a, l_shoulder - r_shoulder) / L
    and that of the hips w_h = cross(a, l_hip - r_hip) / L. A body keeps its
    left on one side of its spine, so in any view w_s and w_h have the same
    sign; a left/right swap of only the shoulders or only the hips flips one of
    them, and the torso quadrilateral becomes a bow-tie. The torso is flagged
    when the signs differ and both |w_s| and |w_h| exceed ``min_width * L``:
    near a profile view both widths shrink to click noise, and a real spine
    twist (up to ~40 degrees between pelvis and thorax) seen from the side it
    splits keeps at least the narrower hips within that margin.
    It needs all four torso joints visible and L > 0; otherwise False.
    A swap of every left/right label at once is not detectable here (it is
    the same picture as the person seen from behind).
    """
    p = np.asarray(poses, np.float64)
    v = np.asarray(visible, bool)
    r_sh, l_sh, r_hip, l_hip = (p[:, j] for j in (_R_SHOULDER, _L_SHOULDER, _R_HIP, _L_HIP))
    axis = (r_sh + l_sh - r_hip - l_hip) / 2.0
    length = np.hypot(axis[:, 0], axis[:, 1])
    safe = np.where(length > 0, length, 1.0)

    def width(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d = b - a
        return (axis[:, 0] * d[:, 1] - axis[:, 1] * d[:, 0]) / safe

    w_s, w_h = width(r_sh, l_sh), width(r_hip, l_hip)
    usable = v[:, [_R_SHOULDER, _L_SHOULDER, _R_HIP, _L_HIP]].all(axis=1) & (length > 0)
    margin = min_width * length
    return usable & (w_s * w_h < 0) & (np.abs(w_s) > margin) & (np.abs(w_h) > margin)


def annotation_faults(poses: np.ndarray, visible: np.ndarray,
                      image_sizes: np.ndarray | None = None) -> np.ndarray:
    """Why each annotation is plainly wrong, or "" when it is usable.

    poses: (N, 14, 2) px; visible: (N, 14) bool; image_sizes: (N, 2) int
    (width, height) px, or None to skip the one rule that needs the image.
    Returns (N,) str: the first rule of ``FILTER_RULES`` the entry fails:
    - non_finite: a visible joint has a NaN or inf coordinate;
    - too_few_visible: fewer than MIN_VISIBLE_JOINTS visible joints;
    - degenerate_size: the visible joints' bounding box has a longer side
      under MIN_POSE_SIZE_PX (a dot, or a person too small to use);
    - lr_swap: the torso's left/right labels cross (``find_crossed_torsos``);
    - outside_image: a visible joint lies outside the image by more than
      max(OUTSIDE_TOLERANCE_PX, OUTSIDE_TOLERANCE_FRAC * longer image side).
    """
    p = np.asarray(poses, np.float64)
    v = np.asarray(visible, bool)
    if p.ndim != 3 or p.shape[1:] != (NUM_JOINTS, 2):
        raise ShapeError("poses", ("N", NUM_JOINTS, 2), p.shape)
    if v.shape != p.shape[:2]:
        raise ShapeError("visible", p.shape[:2], v.shape)
    n = len(p)
    finite = np.isfinite(p).all(axis=-1)
    non_finite = (v & ~finite).any(axis=1)
    # The remaining rules look only at visible, finite joints.
    v = v & finite
    p = np.where(v[..., None], p, 0.0)
    too_few = v.sum(axis=1) < MIN_VISIBLE_JOINTS
    lo = np.where(v[..., None], p, np.inf).min(axis=1)
    hi = np.where(v[..., None], p, -np.inf).max(axis=1)
    with np.errstate(invalid="ignore"):
        extent = np.nan_to_num((hi - lo).max(axis=1), nan=0.0, neginf=0.0)
    degenerate = extent < MIN_POSE_SIZE_PX
    crossed = find_crossed_torsos(p, v)
    outside = np.zeros(n, bool)
    if image_sizes is not None:
        sizes = np.asarray(image_sizes, np.float64).reshape(n, 2)
        tol = np.maximum(OUTSIDE_TOLERANCE_PX, OUTSIDE_TOLERANCE_FRAC * sizes.max(axis=1))[:, None, None]
        beyond = (p < -tol) | (p > sizes[:, None, :] - 1 + tol)
        outside = (beyond.any(axis=-1) & v).any(axis=1)
    reasons = np.full(n, "", dtype=object)
    for rule, mask in reversed(list(zip(FILTER_RULES, (non_finite, too_few, degenerate, crossed, outside)))):
        reasons[mask] = rule
    return reasons
