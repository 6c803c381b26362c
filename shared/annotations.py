"""2D annotation files (LSP, COCO, MPII) read as LSP-14 poses, before any image is decoded.

``read_*_annotations`` parses an annotation file into an ``Annotations``
record (LSP-14 poses, visibility, resolved image paths) without decoding a
single image; missing image files are dropped and counted here.
``shared.sources.load_pool`` builds the searchable pool from them.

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

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.io

from shared.errors import DataSourceError, InvalidInputError, ShapeError
from shared.skeleton import COCO_KEYPOINTS, COCO_TO_LSP, JOINT_INDEX, MPII_TO_LSP, NUM_JOINTS, table_to_indices

FORMATS = ("lsp", "coco", "mpii")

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


def image_folders(json_path: Path, image_dir: str | os.PathLike | None) -> list[Path]:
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
    return _finish(source, ids, names, poses, visible, image_folders(path, image_dir), stats)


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
                   np.array(visible, bool).reshape(-1, NUM_JOINTS), image_folders(path, image_dir), stats)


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
