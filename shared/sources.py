"""2D sources: real images with 2D joint annotations, mapped to LSP-14.

Reading a source is two separable steps:

1. ``read_*_annotations`` parses an annotation file into an ``Annotations``
   record (LSP-14 poses, visibility, resolved image paths) without decoding a
   single image; missing image files are dropped and counted here.
2. ``load_pool`` filters the annotations (``annotation_faults``), decodes the
   images once (``decode_images``, a thread pool over ``cv2.imread``) and
   builds the ``Pool``, mirrored by default.

Conventions (docs/design.md): poses are (.., 14, 2) float32 px in the image frame,
x right, y down; ``visible`` is False for occluded or unannotated joints. The
coordinates of an invisible joint are whatever the annotation file holds
(in LSPET 99% of them lie outside the image: there the flag mostly means "not
in the picture") or 0 when it holds NaN/inf: never use them without looking
at ``visible``.

Supported formats:
- ``"lsp"``: a folder with ``joints.mat`` and ``images/``. The layout is
  detected from the shape of ``joints``: (14, 3, N) is LSP-extended (LSPET,
  flag 1 = visible), (3, 14, N) is the original LSP release (flag 0 =
  visible). Column k is ``images/im{k+1:05d}.jpg`` (LSPET) or
  ``im{k+1:04d}.jpg`` (LSP); both widths are tried, the layout's own first.
  Coordinates are used as stored, as every public LSP loader does.
- ``"coco"``: a COCO keypoint JSON (17 keypoints); one entry per non-crowd
  person annotation. Neck and head top are derived (see ``coco_to_lsp``).
- ``"mpii"``: MMPose's MPII JSON (a list of ``{image, joints (16x2),
  joints_vis (16)}``). MPII stores MATLAB 1-based pixel indices, so 1 is
  subtracted (as MMPose does); ``joints_vis`` = 1 (annotated) is visible.

Image folders of the JSON formats: an explicit ``image_dir`` is the only
folder used when given. Otherwise each file name is looked up, in order, in the
JSON's own folder (the layout of ``shared/data/samples``), in
``<json folder>/../images`` (MMPose's MPII layout) and in
``<json folder>/../<split>`` where split is the JSON name's last ``_`` token
(COCO's ``annotations/person_keypoints_val2017.json`` -> ``../val2017``).

Ids: ``"<source>/<image stem>"`` for LSP (source = the folder's name, e.g.
``"lspet/im00001"``), ``"coco/<image stem>#<annotation id>"``,
``"mpii/<image stem>#<person ordinal in that image>"``; a mirrored entry
appends ``"#m"``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import scipy.io

from shared.errors import DataSourceError, EmptyPoolError, InvalidInputError, ShapeError
from shared.skeleton import (
    COCO_KEYPOINTS, COCO_TO_LSP, JOINT_INDEX, MPII_TO_LSP, NUM_JOINTS, flip_joints, table_to_indices,
)

log = logging.getLogger(__name__)

FORMATS = ("lsp", "coco", "mpii")
MIRROR_SUFFIX = "#m"

# --- Filter thresholds (see ``annotation_faults``). -------------------------------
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

# COCO head top from the face (see ``coco_to_lsp``). Adult proportions: the
# shoulder line lies ~19 cm below the eyes and ~16 cm below the nose tip; the
# head top ~12 cm above the eyes and ~17 cm above the nose; the shoulder joints
# are ~35 cm apart. Gains are (distance above the face point) / (shoulders to
# face point) and / (shoulder width).
HEAD_GAIN_EYE_LEVEL = (0.6, 0.35)
HEAD_GAIN_NOSE = (0.95, 0.5)

_COCO = {name: i for i, name in enumerate(COCO_KEYPOINTS)}
_COCO_LIMB_INDICES = np.array([COCO_TO_LSP[n] for n in COCO_TO_LSP], dtype=np.intp)
_COCO_LIMB_TARGETS = np.array([JOINT_INDEX[n] for n in COCO_TO_LSP], dtype=np.intp)
_COCO_EYE_LEVEL = np.array([_COCO[n] for n in ("l_eye", "r_eye", "l_ear", "r_ear")], dtype=np.intp)
_MPII_INDICES = table_to_indices(MPII_TO_LSP)

_R_SHOULDER, _L_SHOULDER = JOINT_INDEX["r_shoulder"], JOINT_INDEX["l_shoulder"]
_R_HIP, _L_HIP = JOINT_INDEX["r_hip"], JOINT_INDEX["l_hip"]


@dataclass
class Pool:
    """The annotated 2D pool Q that the matcher searches (Eq. 3).

    poses: (N, 14, 2) float32 px, in the frame of the entry's (possibly
        mirrored) image.
    visible: (N, 14) bool; False for occluded or unannotated joints.
    image_index: (N,) int, index into ``images``; a mirrored entry shares the
        decoded image of its original.
    mirrored: (N,) bool; True when the entry is the left/right mirror of its
        image (its pixels are ``images[image_index][:, ::-1]``).
    images: decoded BGR uint8 images (H, W, 3), one per distinct file.
    ids: (N,) entry ids such as ``"lspet/im00001"`` or ``"lspet/im00001#m"``.
    stats: counts reported by the loaders (found, skipped, filtered, ...).
    """

    poses: np.ndarray
    visible: np.ndarray
    image_index: np.ndarray
    mirrored: np.ndarray
    images: list[np.ndarray]
    ids: list[str]
    stats: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.ids)


@dataclass
class Annotations:
    """The parsed annotations of one source, before any image is decoded.

    source: the id prefix (``"lspet"``, ``"coco"``, ...).
    ids: (N,) base entry ids (never ``"#m"``).
    image_paths: (N,) existing image files; entries of the same image share one.
    poses: (N, 14, 2) float32 px; visible: (N, 14) bool.
    stats: ``annotations`` (person records read), ``images_found`` and
        ``images_missing`` (distinct files), and format-specific skips.
    """

    source: str
    ids: list[str]
    image_paths: list[Path]
    poses: np.ndarray
    visible: np.ndarray
    stats: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.ids)

    def select(self, keep: np.ndarray) -> "Annotations":
        """The entries where the (N,) bool mask ``keep`` is True (stats shared)."""
        idx = np.flatnonzero(keep)
        return Annotations(self.source, [self.ids[i] for i in idx], [self.image_paths[i] for i in idx],
                           self.poses[idx], self.visible[idx], self.stats)


# --- Pure array functions ------------------------------------------------------------


def mirror_pose(pose_2d: np.ndarray, width: float | np.ndarray) -> np.ndarray:
    """The pose in the left/right mirrored image.

    pose_2d: (..., 14, 2) px; width: image width in px, a scalar or an array
    broadcasting against (...). Returns (..., 14, 2) px: x -> width - 1 - x
    (pixel centres map onto pixel centres of ``image[:, ::-1]``), then the
    joints swap left and right names (``skeleton.flip_joints``). Mirroring
    twice gives the input back.
    """
    out = np.array(pose_2d, copy=True)
    out[..., 0] = np.asarray(width, out.dtype)[..., None] - 1 - out[..., 0]
    return flip_joints(out, axis=-2)


def mirror_visible(visible: np.ndarray) -> np.ndarray:
    """(..., 14) visibility of the mirrored pose (the left/right names swap)."""
    return flip_joints(visible, axis=-1)


def coco_to_lsp(keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Map COCO-17 keypoints to LSP-14.

    keypoints: (..., 17, 3) with x, y px and the COCO flag v (0 unlabelled,
    1 labelled but occluded, 2 visible). Returns (poses (..., 14, 2) float32
    px, visible (..., 14) bool), visible meaning v == 2.

    The 12 limb joints map by ``skeleton.COCO_TO_LSP``. The two joints COCO
    lacks are derived from labelled points (v >= 1), and are visible iff every
    point used is visible:
    - neck = the midpoint of the two shoulders;
    - head top = F + u * max(a |F - S|, b |l_shoulder - r_shoulder|): it
      continues the line from the shoulder midpoint S through the face point
      F (u the unit vector from S to F, straight up when F == S). F is the
      mean of the labelled eye-level points (eyes and ears; (a, b) =
      HEAD_GAIN_EYE_LEVEL), or the nose when none is labelled
      (HEAD_GAIN_NOSE). The shoulder-width term keeps the head from
      collapsing onto the face when the shoulders are hunched up to it.
    A derived joint whose inputs are unlabelled is invisible, at S (or 0).
    """
    kp = np.asarray(keypoints, np.float64)
    if kp.shape[-2:] != (len(COCO_KEYPOINTS), 3):
        raise ShapeError("keypoints", ("...", len(COCO_KEYPOINTS), 3), kp.shape)
    xy, flag = kp[..., :2], kp[..., 2]
    labelled, seen = flag > 0, flag >= 2
    poses = np.zeros(kp.shape[:-2] + (NUM_JOINTS, 2))
    visible = np.zeros(kp.shape[:-2] + (NUM_JOINTS,), bool)
    poses[..., _COCO_LIMB_TARGETS, :] = xy[..., _COCO_LIMB_INDICES, :]
    visible[..., _COCO_LIMB_TARGETS] = seen[..., _COCO_LIMB_INDICES]

    sh = np.array([_COCO["r_shoulder"], _COCO["l_shoulder"]])
    shoulders_labelled = labelled[..., sh].all(axis=-1)
    shoulder_mid = xy[..., sh, :].mean(axis=-2) * shoulders_labelled[..., None]
    poses[..., JOINT_INDEX["neck"], :] = shoulder_mid
    visible[..., JOINT_INDEX["neck"]] = seen[..., sh].all(axis=-1)

    w = labelled[..., _COCO_EYE_LEVEL]
    n_eye = w.sum(axis=-1)
    eye_mean = (xy[..., _COCO_EYE_LEVEL, :] * w[..., None]).sum(axis=-2) / np.maximum(n_eye, 1)[..., None]
    use_eyes = n_eye > 0
    use_nose = ~use_eyes & labelled[..., _COCO["nose"]]
    face = np.where(use_eyes[..., None], eye_mean, xy[..., _COCO["nose"], :])
    gains = np.where(use_eyes[..., None], HEAD_GAIN_EYE_LEVEL, HEAD_GAIN_NOSE)
    up = face - shoulder_mid
    up_len = np.linalg.norm(up, axis=-1)
    unit = np.where((up_len > 0)[..., None], up / np.maximum(up_len, 1e-9)[..., None], (0.0, -1.0))
    shoulder_width = np.linalg.norm(xy[..., sh[1], :] - xy[..., sh[0], :], axis=-1)
    rise = np.maximum(gains[..., 0] * up_len, gains[..., 1] * shoulder_width)
    has_head = shoulders_labelled & (use_eyes | use_nose)
    poses[..., JOINT_INDEX["head_top"], :] = np.where(
        has_head[..., None], face + rise[..., None] * unit, shoulder_mid)
    # Visible iff every labelled point used is visible (unlabelled eyes weigh 0).
    eyes_seen = (seen[..., _COCO_EYE_LEVEL] | ~w).all(axis=-1)
    face_seen = np.where(use_eyes, eyes_seen, seen[..., _COCO["nose"]])
    visible[..., JOINT_INDEX["head_top"]] = has_head & face_seen & visible[..., JOINT_INDEX["neck"]]
    return poses.astype(np.float32), visible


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


# --- Annotation readers (no image decoding) -------------------------------------------


def read_lsp_joints(mat_path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, str]:
    """Read an LSP/LSPET ``joints.mat``.

    Returns (poses (N, 14, 2) float32 px, visible (N, 14) bool, layout) with
    layout ``"lspet"`` for a (14, 3, N) array (flag 1 = visible) or ``"lsp"``
    for a (3, 14, N) array (flag 0 = visible). Raises DataSourceError for an
    unreadable file, a missing ``joints`` variable, another shape, or flags
    other than 0/1.
    """
    path = Path(mat_path)
    try:
        mat = scipy.io.loadmat(str(path))
    except (OSError, ValueError, NotImplementedError, scipy.io.matlab.MatReadError) as exc:
        raise DataSourceError(str(path), f"cannot read as a MATLAB file ({exc})") from exc
    if "joints" not in mat:
        raise DataSourceError(str(path), "has no 'joints' variable")
    joints = np.asarray(mat["joints"], np.float64)
    if joints.ndim == 3 and joints.shape[:2] == (NUM_JOINTS, 3):
        layout, per_entry = "lspet", joints.transpose(2, 0, 1)          # (N, 14, 3)
        visible = per_entry[..., 2] == 1
    elif joints.ndim == 3 and joints.shape[:2] == (3, NUM_JOINTS):
        layout, per_entry = "lsp", joints.transpose(2, 1, 0)            # (N, 14, 3)
        visible = per_entry[..., 2] == 0
    else:
        raise DataSourceError(
            str(path), f"'joints' has shape {joints.shape}; expected (14, 3, N) (LSPET) or (3, 14, N) (LSP)")
    flags = per_entry[..., 2]
    if not np.isin(flags, (0, 1)).all():
        raise DataSourceError(str(path), f"visibility flags must be 0 or 1, found {np.unique(flags)[:5]}")
    return per_entry[..., :2].astype(np.float32), visible, layout


def read_lsp_annotations(folder: str | os.PathLike) -> Annotations:
    """Annotations of an LSP or LSPET folder (``joints.mat`` + ``images/``).

    The source name is the folder's name. Entries whose image file is absent
    are dropped and counted in ``stats["images_missing"]``.
    """
    root = Path(folder)
    if not root.is_dir():
        raise DataSourceError(str(root), "is not a folder (expected joints.mat and images/)")
    poses, visible, layout = read_lsp_joints(root / "joints.mat")
    widths = (5, 4) if layout == "lspet" else (4, 5)
    images = root / "images"
    source = root.resolve().name
    ids, paths, keep = [], [], np.zeros(len(poses), bool)
    for k in range(len(poses)):
        for w in widths:
            path = images / f"im{k + 1:0{w}d}.jpg"
            if path.is_file():
                ids.append(f"{source}/{path.stem}")
                paths.append(path)
                keep[k] = True
                break
    stats = {"annotations": len(poses), "images_found": int(keep.sum()),
             "images_missing": int((~keep).sum())}
    return Annotations(source, ids, paths, poses[keep], visible[keep], stats)


def _image_folders(json_path: Path, image_dir: str | os.PathLike | None) -> list[Path]:
    if image_dir is not None:
        return [Path(image_dir)]
    here = json_path.parent
    split = json_path.stem.rsplit("_", 1)[-1]
    return [here, here.parent / "images", here.parent / split]


def _resolve_images(names: Sequence[str], folders: Sequence[Path]) -> dict[str, Path | None]:
    """name -> the first existing ``folder / name`` (or None), for distinct names."""
    found: dict[str, Path | None] = {}
    for name in names:
        if name not in found:
            found[name] = next((f / name for f in folders if (f / name).is_file()), None)
    return found


def _read_json(path: Path) -> object:
    try:
        with path.open("rb") as fh:
            return json.load(fh)
    except OSError as exc:
        raise DataSourceError(str(path), f"cannot read ({exc})") from exc
    except ValueError as exc:
        raise DataSourceError(str(path), f"is not valid JSON ({exc})") from exc


def _finish(source: str, ids: list[str], names: list[str], poses: np.ndarray, visible: np.ndarray,
            folders: Sequence[Path], stats: dict[str, int]) -> Annotations:
    resolved = _resolve_images(names, folders)
    keep = np.array([resolved[n] is not None for n in names], bool)
    stats["images_found"] = sum(p is not None for p in resolved.values())
    stats["images_missing"] = sum(p is None for p in resolved.values())
    idx = np.flatnonzero(keep)
    return Annotations(source, [ids[i] for i in idx], [resolved[names[i]] for i in idx],
                       poses[idx], visible[idx], stats)


def read_coco_annotations(json_path: str | os.PathLike, image_dir: str | os.PathLike | None = None,
                          source: str = "coco") -> Annotations:
    """Person annotations of a COCO keypoint JSON, mapped by ``coco_to_lsp``.

    Crowd annotations (``iscrowd``) are skipped (``stats["skipped_crowd"]``),
    as are other categories. Raises DataSourceError when the file is not a
    COCO keypoint file (no images/annotations, keypoints not 17 x 3, an
    annotation of an unknown image, keypoint names not COCO's).
    """
    path = Path(json_path)
    data = _read_json(path)
    if not isinstance(data, dict) or not {"images", "annotations"} <= data.keys():
        raise DataSourceError(str(path), "not a COCO file: needs 'images' and 'annotations'")
    person_ids = set()
    for cat in data.get("categories", []):
        if "keypoints" in cat:
            names = tuple(n.replace("left_", "l_").replace("right_", "r_") for n in cat["keypoints"])
            if names != COCO_KEYPOINTS:
                raise DataSourceError(str(path), f"category {cat.get('name')!r} has keypoints {names}, "
                                                 "not the COCO-17 set")
            person_ids.add(cat["id"])
    images = {im["id"]: im["file_name"] for im in data["images"]}
    ids, names, keypoints = [], [], []
    stats = {"annotations": 0, "skipped_crowd": 0}
    for ann in data["annotations"]:
        if person_ids and ann.get("category_id") not in person_ids:
            continue
        if ann.get("iscrowd", 0):
            stats["skipped_crowd"] += 1
            continue
        kp = np.asarray(ann.get("keypoints", ()), np.float64)
        if kp.size != 3 * len(COCO_KEYPOINTS):
            raise DataSourceError(str(path), f"annotation {ann.get('id')}: {kp.size} keypoint values, "
                                             f"expected {3 * len(COCO_KEYPOINTS)}")
        if ann.get("image_id") not in images:
            raise DataSourceError(str(path), f"annotation {ann.get('id')} refers to unknown image "
                                             f"{ann.get('image_id')}")
        name = images[ann["image_id"]]
        stats["annotations"] += 1
        ids.append(f"{source}/{Path(name).stem}#{ann['id']}")
        names.append(name)
        keypoints.append(kp.reshape(len(COCO_KEYPOINTS), 3))
    kps = np.array(keypoints).reshape(-1, len(COCO_KEYPOINTS), 3)
    poses, visible = coco_to_lsp(kps)
    return _finish(source, ids, names, poses, visible, _image_folders(path, image_dir), stats)


def read_mpii_annotations(json_path: str | os.PathLike, image_dir: str | os.PathLike | None = None,
                          source: str = "mpii") -> Annotations:
    """Person annotations of an MMPose-style MPII JSON, mapped by ``skeleton.MPII_TO_LSP``.

    Raises DataSourceError when the file is not a list of records with
    ``image``, ``joints`` (16 x 2) and ``joints_vis`` (16).
    """
    path = Path(json_path)
    data = _read_json(path)
    if not isinstance(data, list):
        raise DataSourceError(str(path), "not an MMPose MPII file: expected a list of person records")
    ids, names, poses, visible = [], [], [], []
    ordinal: dict[str, int] = {}
    for i, rec in enumerate(data):
        vis = rec.get("joints_vis", rec.get("joint_vis")) if isinstance(rec, dict) else None
        try:
            joints = np.asarray(rec["joints"], np.float64)
            vis = np.asarray(vis, np.float64)
            name = str(rec["image"])
        except (KeyError, TypeError, ValueError) as exc:
            raise DataSourceError(str(path), f"record {i}: needs image, joints and joints_vis") from exc
        if joints.shape != (16, 2) or vis.shape != (16,):
            raise DataSourceError(str(path), f"record {i}: joints {joints.shape} / joints_vis {vis.shape}, "
                                             "expected (16, 2) / (16,)")
        n = ordinal.get(name, 0)
        ordinal[name] = n + 1
        ids.append(f"{source}/{Path(name).stem}#{n}")
        names.append(name)
        poses.append(joints[_MPII_INDICES] - 1.0)
        visible.append(vis[_MPII_INDICES] > 0)
    stats = {"annotations": len(ids)}
    return _finish(source, ids, names, np.array(poses, np.float32).reshape(-1, NUM_JOINTS, 2),
                   np.array(visible, bool).reshape(-1, NUM_JOINTS), _image_folders(path, image_dir), stats)


def read_annotations(fmt: str, path: str | os.PathLike) -> Annotations:
    """Dispatch on ``fmt`` (one of FORMATS) to the matching reader."""
    readers = {"lsp": read_lsp_annotations, "coco": read_coco_annotations, "mpii": read_mpii_annotations}
    if fmt not in readers:
        raise InvalidInputError(f"unknown 2D source format {fmt!r}; expected one of {FORMATS}",
                                format=fmt)
    path = Path(path)
    if not path.exists():
        raise DataSourceError(str(path), "does not exist")
    return readers[fmt](path)


# --- Images -------------------------------------------------------------------------------


def _read_image(path: Path) -> np.ndarray | None:
    # Annotations are in the stored pixel grid, so EXIF rotation must not apply.
    image = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None or image.shape[0] < 2 or image.shape[1] < 2:
        return None
    return image


def decode_images(paths: Sequence[str | os.PathLike], workers: int | None = None) -> list[np.ndarray | None]:
    """Decode image files to BGR uint8 (H, W, 3), in order; None where unreadable.

    ``cv2.imread`` releases the GIL, so a thread pool of ``workers`` threads
    (default: the CPU count, at most 16) decodes files in parallel.
    """
    workers = workers or min(16, os.cpu_count() or 1)
    if workers <= 1 or len(paths) < 2:
        return [_read_image(Path(p)) for p in paths]
    with ThreadPoolExecutor(workers) as ex:
        return list(ex.map(lambda p: _read_image(Path(p)), paths, chunksize=64))


# --- The pool ------------------------------------------------------------------------------


def base_id(entry_id: str) -> str:
    """The id of an entry's original (``"x#m"`` -> ``"x"``)."""
    return entry_id[:-len(MIRROR_SUFFIX)] if entry_id.endswith(MIRROR_SUFFIX) else entry_id


def _add(counts: dict[str, int], key: str, value: int) -> None:
    counts[key] = counts.get(key, 0) + int(value)


def _drop_faults(ann: Annotations, counts: dict[str, int], image_sizes: np.ndarray | None = None) -> Annotations:
    """The entries of ``ann`` without faults, counting each rule in ``counts``."""
    reasons = annotation_faults(ann.poses, ann.visible, image_sizes)
    for rule in FILTER_RULES:
        _add(counts, f"filtered_{rule}", np.sum(reasons == rule))
    return ann.select(reasons == "")


def load_pool(sources: list[tuple[str, Path]], mirror: bool = True, exclude_ids: set[str] | None = None,
              max_images: int | None = None) -> Pool:
    """Load 2D sources into one Pool, decoding each image once.

    sources: ``(format, path)`` pairs, format one of FORMATS (see module doc).
    mirror: append the left/right mirror of every entry (``ids`` + ``"#m"``,
        same ``image_index``, pose in the mirrored image frame); the mirrored
        block follows the originals, so entry i + N mirrors entry i.
    exclude_ids: base ids to leave out (a trailing ``"#m"`` is ignored), before
        mirroring, e.g. a held-out validation set.
    max_images: decode at most this many distinct images: the first ones, in
        source order, among the entries that pass the annotation-only filters.

    ``stats`` keys, per source (``"<source>/<key>"``), in the order of the
    steps: ``annotations``, ``images_found``, ``images_missing`` (reader),
    ``excluded``, ``filtered_<rule>`` for each of FILTER_RULES, ``capped``
    (entries beyond max_images), ``images_unreadable`` (found but not
    decodable; their entries are dropped), ``kept``; then the totals
    ``entries`` (after mirroring) and ``images``. The order is deterministic:
    sources in the given order, entries in file order. Raises EmptyPoolError
    when no entry survives and InvalidInputError when two entries share an id.
    """
    exclude = {base_id(i) for i in (exclude_ids or ())}
    counts: dict[str, dict[str, int]] = {}
    parts: list[Annotations] = []
    for fmt, path in sources:
        ann = read_annotations(fmt, path)
        c = counts.setdefault(ann.source, {})
        for key, value in ann.stats.items():
            _add(c, key, value)
        excluded = np.array([i in exclude for i in ann.ids], bool)
        _add(c, "excluded", excluded.sum())
        parts.append(_drop_faults(ann.select(~excluded), c))

    if max_images is not None:
        chosen: set[Path] = set()
        for k, ann in enumerate(parts):
            for p in ann.image_paths:
                if len(chosen) < max_images:
                    chosen.add(p)
            keep = np.array([p in chosen for p in ann.image_paths], bool)
            _add(counts[ann.source], "capped", (~keep).sum())
            parts[k] = ann.select(keep)

    all_ids = [i for ann in parts for i in ann.ids]
    if len(set(all_ids)) != len(all_ids):
        seen: set[str] = set()
        dupes = sorted({i for i in all_ids if i in seen or seen.add(i)})[:5]
        raise InvalidInputError(f"duplicate 2D entry ids across sources, e.g. {dupes}", ids=dupes)

    distinct = list(dict.fromkeys(p for ann in parts for p in ann.image_paths))
    started = time.perf_counter()
    decoded = dict(zip(distinct, decode_images(distinct)))
    log.info("decoded %d images in %.1f s", len(distinct), time.perf_counter() - started)

    images: list[np.ndarray] = []
    slot: dict[Path, int] = {}
    for k, ann in enumerate(parts):
        c = counts[ann.source]
        _add(c, "images_unreadable", len({p for p in ann.image_paths if decoded[p] is None}))
        ann = ann.select(np.array([decoded[p] is not None for p in ann.image_paths], bool))
        sizes = np.array([decoded[p].shape[1::-1] for p in ann.image_paths], np.int64).reshape(-1, 2)
        ann = _drop_faults(ann, c, sizes)
        _add(c, "kept", len(ann))
        for p in ann.image_paths:
            if p not in slot:
                slot[p] = len(images)
                images.append(decoded[p])
        parts[k] = ann

    stats = {f"{source}/{key}": value for source, c in counts.items() for key, value in c.items()}
    ids = [i for ann in parts for i in ann.ids]
    if not ids:
        raise EmptyPoolError("no usable 2D entry in the given sources", stats=stats)
    poses = np.concatenate([ann.poses for ann in parts]).astype(np.float32)
    visible = np.concatenate([ann.visible for ann in parts])
    image_index = np.array([slot[p] for ann in parts for p in ann.image_paths], np.int64)
    # Invisible joints may hold NaN/inf in the file; keep the arithmetic finite.
    poses[~np.isfinite(poses)] = 0.0
    mirrored = np.zeros(len(ids), bool)
    if mirror:
        widths = np.array([im.shape[1] for im in images], np.float32)[image_index]
        poses = np.concatenate([poses, mirror_pose(poses, widths)])
        visible = np.concatenate([visible, mirror_visible(visible)])
        image_index = np.concatenate([image_index, image_index])
        mirrored = np.concatenate([mirrored, np.ones(len(ids), bool)])
        ids = ids + [i + MIRROR_SUFFIX for i in ids]
    stats["entries"] = len(ids)
    stats["images"] = len(images)
    return Pool(poses, visible, image_index, mirrored, images, ids, stats)


def pool_image(pool: Pool, i: int) -> np.ndarray:
    """The (H, W, 3) BGR image of entry i, in the frame of its pose.

    A view, never a copy: a mirrored entry gets ``image[:, ::-1]`` (negative
    stride; call ``np.ascontiguousarray`` where a contiguous buffer is needed).
    """
    image = pool.images[int(pool.image_index[i])]
    return image[:, ::-1] if pool.mirrored[i] else image


def subset_pool(pool: Pool, indices: Sequence[int] | np.ndarray) -> Pool:
    """The entries at ``indices`` (in that order) as a new Pool.

    Only the images those entries use are kept (shared, not copied), and
    ``image_index`` is renumbered; stats are copied.
    """
    idx = np.asarray(indices, np.int64).reshape(-1)
    used, image_index = np.unique(pool.image_index[idx], return_inverse=True)
    return Pool(pool.poses[idx], pool.visible[idx], image_index.astype(np.int64), pool.mirrored[idx],
                [pool.images[k] for k in used], [pool.ids[k] for k in idx], dict(pool.stats))


def split_ids(ids: Iterable[str], n: int, seed: int = 0) -> tuple[list[str], list[str]]:
    """Pick a seeded, deterministic held-out set of about n base ids.

    ids: entry ids (e.g. ``pool.ids`` or ``Annotations.ids``); ``"#m"`` is
    stripped and duplicates merge. Entries of one image (the id up to its
    first ``"#"``, e.g. COCO persons) go to the same side, so no image's pixels
    leak from the held-out set into the pool. Whole images are drawn in a
    seeded random order until at least n ids are held out (exactly n when each
    image holds one person). Returns (held_out, rest), each sorted.
    """
    bases = sorted({base_id(i) for i in ids})
    if not 0 <= n <= len(bases):
        raise InvalidInputError(f"cannot hold out {n} of {len(bases)} ids", n=n, available=len(bases))
    groups: dict[str, list[str]] = {}
    for b in bases:
        groups.setdefault(b.split("#", 1)[0], []).append(b)
    keys = sorted(groups)
    order = np.random.default_rng(seed).permutation(len(keys))
    held: list[str] = []
    for k in order:
        if len(held) >= n:
            break
        held.extend(groups[keys[k]])
    held_set = set(held)
    return sorted(held), [b for b in bases if b not in held_set]


def read_id_list(path: str | os.PathLike) -> set[str]:
    """Ids from a JSON file: a list of strings, or an object with an ``ids`` list."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise DataSourceError(str(path), f"unreadable id list: {e}") from e
    ids = data.get("ids") if isinstance(data, dict) else data
    if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
        raise DataSourceError(str(path), "expected a JSON list of id strings or {\"ids\": [...]}")
    return set(ids)


def parse_source_arg(text: str) -> tuple[str, Path]:
    """``FORMAT:PATH`` (a command-line argument) -> (format, Path); the path may itself contain ':'."""
    fmt, sep, path = text.partition(":")
    if not sep or not fmt or not path:
        raise argparse.ArgumentTypeError(f"expected FORMAT:PATH, got {text!r}")
    return fmt, Path(path)


def check_excluded(pool: Pool, exclude_ids: set[str] | None) -> None:
    """Prove that none of ``exclude_ids`` (e.g. held-out validation photos) is in the pool.

    Raises InvalidInputError naming a few of those that are (by base id, so a
    mirrored entry counts too).
    """
    leaked = (exclude_ids or set()) & {base_id(i) for i in pool.ids}
    if leaked:
        raise InvalidInputError(f"{len(leaked)} excluded ids are in the pool, e.g. {sorted(leaked)[:3]}",
                                count=len(leaked))
