"""3D sources: BVH (CMU rigs) and Human3.6M poses, and the de-duplicated pose library.

Everything this module returns is in LSP-14 order, in millimetres, in the world
frame of camera.py: **z up**, right-handed.

BVH
---
``load_bvh`` reads a file (``shared.bvh``: parsing and forward kinematics),
picks the rig whose table in ``skeleton.BVH_RIGS`` names joints that all
exist in the file (skeleton.py documents each rig's ``neck`` and
``head_top``, and the End Site added where a rig has no head top), so the
root's name does not matter. It converts lengths to millimetres by the matched
rig's unit (``skeleton.BVH_RIG_MM_PER_UNIT``: the unit is a property of the
exporter, so the table that matched decides it; a caller may override it with
``mm_per_unit``), drops an added calibration T-pose in frame 0 (see
``load_bvh``), and turns the BVH y-up frame into the world z-up frame by the
proper rotation ``(x, y, z)_bvh -> (x, -z, y)`` (``bvh.BVH_TO_WORLD``).

Non-finite channel values are passed through: the joints that depend on them
are non-finite in that frame, and ``build_library`` drops such poses and counts
them (see there).

Human3.6M
---------
``load_h36m`` reads one subject's npz (one (frames, 32, 3) array per sequence
keyed ``{action}_{subaction}``, mm, z up) and maps it with
``skeleton.H36M_TO_LSP``.

Pose library
------------
``build_library`` loads the sources, aligns every pose (``distinct.align_poses``)
and keeps the subset of ``distinct.select_distinct_poses``: the paper's rule
that every kept pose differs from every other kept pose by at least 5 cm in at
least one joint.
"""

from __future__ import annotations

import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared.bvh import bvh_to_lsp, is_tpose, match_bvh_rig, read_bvh
from shared.distinct import align_poses, select_distinct_poses
from shared.errors import DataSourceError, EmptyPoolError, InvalidInputError
from shared.skeleton import BVH_RIG_MM_PER_UNIT, H36M_TO_LSP, table_to_indices

#: Source formats of ``iter_source`` and ``build_library``.
MOCAP_FORMATS: tuple[str, ...] = ("bvh", "h36m")

H36M_NUM_JOINTS = 32
_H36M_META_KEYS = ("joint_names", "parents", "fps")


@dataclass
class MocapClip:
    """One MoCap sequence in LSP-14 order.

    id: sequence id, e.g. ``"h36m/S1/walking_1"`` or ``"cmu/walk/02_01"``.
    poses: (F, 14, 3) float64 mm, world frame (z up), as captured (not centred).
    frames: (F,) int, frame index of each pose in the source file (original
        numbering: dropped leading frames leave a gap at the start).
    fps: frames per second of the source.
    rig: name of the skeleton the clip came from (``"h36m"`` or a BVH_RIGS key).
    """

    id: str
    poses: np.ndarray
    frames: np.ndarray
    fps: float
    rig: str


@dataclass
class PoseLibrary:
    """MoCap poses in LSP-14 order, ready to be viewed by virtual cameras.

    poses: (M, 14, 3) float32 mm, world frame (z up), torso centre at the origin.
    ids: (M,) MoCap sequence id of each pose, e.g. ``"h36m/S1/walking_1"`` or
        ``"cmu/walk/02_01"``.
    frames: (M,) int, frame index of each pose in its sequence (original frame
        numbering, after dropping any added T-pose frame).
    stats: per source id prefix, {"given": poses read, "kept": poses kept}.
    """

    poses: np.ndarray
    ids: list[str]
    frames: np.ndarray
    stats: dict[str, dict[str, int]] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.ids)


# --- BVH clips ------------------------------------------------------------------


def load_bvh(path: str | Path, sequence_id: str | None = None, mm_per_unit: float | None = None,
             drop_added_tpose: bool = True) -> MocapClip:
    """Load a BVH file as LSP-14 poses in mm, world frame (z up).

    sequence_id: the clip id (default ``"<parent folder>/<stem>"``).
    mm_per_unit: millimetres per file unit (default: the matched rig's
        ``skeleton.BVH_RIG_MM_PER_UNIT``).
    drop_added_tpose: drop frame 0 when it is an added calibration T-pose:
        frame 0 is a T-pose (``is_tpose``) and frame 1 is not. (Some iClone
        conversions put one in front of the motion; a clip that really starts
        by holding a T-pose keeps it.) Kept frames keep their file numbers.
    Raises DataSourceError (missing or malformed file), UnknownJointError (no
    rig table matches), InvalidInputError (bad mm_per_unit).
    """
    path = Path(path)
    bvh = read_bvh(path)
    rig = match_bvh_rig(bvh.skeleton.names, str(path))
    if mm_per_unit is not None and not mm_per_unit > 0:
        raise InvalidInputError(f"mm_per_unit must be positive, got {mm_per_unit}")
    poses = bvh_to_lsp(bvh, rig, BVH_RIG_MM_PER_UNIT[rig] if mm_per_unit is None else float(mm_per_unit))
    frames = np.arange(len(poses))
    if drop_added_tpose and len(poses) > 1:
        first_two = is_tpose(poses[:2])
        if first_two[0] and not first_two[1]:
            poses, frames = poses[1:], frames[1:]
    return MocapClip(id=sequence_id or f"{path.parent.name}/{path.stem}", poses=poses, frames=frames,
                     fps=1.0 / bvh.frame_time_s, rig=rig)


# --- Human3.6M ----------------------------------------------------------------------

def load_h36m(path: str | Path) -> list[MocapClip]:
    """Load one Human3.6M subject npz (e.g. ``S1.npz``) as LSP-14 clips.

    The file holds one (frames, 32, 3) mm z-up array per sequence, keyed
    ``{action}_{subaction}``, plus ``joint_names``, ``parents`` and ``fps``.
    Returns one clip per sequence in sorted key order, with ids
    ``"h36m/<subject>/<key>"`` (subject = file stem). Raises DataSourceError
    when the file is missing, unreadable or has arrays of another shape.
    """
    path = Path(path)
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise DataSourceError(str(path), f"cannot read H3.6M npz: {exc}") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise DataSourceError(str(path), "not an npz archive")
    with data:
        if "fps" not in data.files or "joint_names" not in data.files:
            raise DataSourceError(str(path), "not an H3.6M pose file: lacks 'fps' or 'joint_names'")
        if len(data["joint_names"]) != H36M_NUM_JOINTS:
            raise DataSourceError(str(path), f"expected {H36M_NUM_JOINTS} joint names, "
                                             f"got {len(data['joint_names'])}")
        fps = float(data["fps"])
        index = table_to_indices(H36M_TO_LSP)
        clips = []
        for key in sorted(k for k in data.files if k not in _H36M_META_KEYS):
            arr = data[key]
            if arr.ndim != 3 or arr.shape[1:] != (H36M_NUM_JOINTS, 3):
                raise DataSourceError(str(path), f"sequence {key!r}: expected shape (frames, 32, 3), "
                                                 f"got {arr.shape}")
            clips.append(MocapClip(id=f"h36m/{path.stem}/{key}", poses=arr[:, index].astype(np.float64),
                                   frames=np.arange(arr.shape[0]), fps=fps, rig="h36m"))
    return clips


# --- Sources ------------------------------------------------------------------------

def source_prefix(fmt: str, path: Path) -> str:
    """Id prefix that every clip of a source starts with (the key of its stats).

    bvh: the folder's name, or ``"<parent>/<stem>"`` for one file;
    h36m: ``"h36m"`` for a folder, ``"h36m/<stem>"`` for one file.
    """
    _check_format(fmt, path)
    if fmt == "bvh":
        return path.name if path.is_dir() else f"{path.parent.name}/{path.stem}"
    return "h36m" if path.is_dir() else f"h36m/{path.stem}"


def _check_format(fmt: str, path: Path) -> None:
    if fmt not in MOCAP_FORMATS:
        raise DataSourceError(str(path), f"unknown MoCap format {fmt!r} (expected one of {MOCAP_FORMATS})")


def iter_source(fmt: str, path: str | Path) -> Iterator[MocapClip]:
    """Clips of one source in a deterministic (sorted) order.

    fmt "bvh": a .bvh file, or a folder searched recursively for ``*.bvh``
    (ids ``"<folder name>/<relative path without suffix>"``).
    fmt "h36m": an npz file, or a folder of ``*.npz``.
    Raises DataSourceError for a missing path, an unknown format, or a folder
    without any matching file.
    """
    path = Path(path)
    _check_format(fmt, path)
    if not path.exists():
        raise DataSourceError(str(path), "no such file or folder")
    suffix = ".bvh" if fmt == "bvh" else ".npz"
    if not path.is_dir():
        files = [path]
    elif fmt == "bvh":
        files = sorted(path.rglob(f"*{suffix}"))
    else:
        files = sorted(path.glob(f"*{suffix}"))
    if not files:
        raise DataSourceError(str(path), f"folder holds no {suffix} file")
    for f in files:
        if fmt == "h36m":
            yield from load_h36m(f)
        elif path.is_dir():
            yield load_bvh(f, sequence_id=f"{path.name}/{f.relative_to(path).with_suffix('').as_posix()}")
        else:
            yield load_bvh(f)


# --- Pose library -------------------------------------------------------------------


def build_library(sources: Sequence[tuple[str, str | Path]], min_distance_mm: float = 50.0,
                  block_size: int = 2048) -> PoseLibrary:
    """Load MoCap sources and keep the poses that are at least 5 cm apart.

    sources: ``(format, path)`` pairs, format ``"bvh"`` (a file, or a folder
    searched recursively for ``*.bvh``) or ``"h36m"`` (an npz file, or a
    folder of them). Poses are aligned by ``align_poses`` (torso centre at the
    origin, hips line along +x) and selected by ``select_distinct_poses`` over
    all sources together, in source order, then file order, then frame order.

    Poses with a non-finite coordinate (NaN or inf in a source) are dropped
    before selection and counted: never silently passed on. stats holds, per
    source (key: ``source_prefix``), ``given`` (poses read, non-finite ones
    included), ``nonfinite`` (dropped for that) and ``kept``.
    Raises DataSourceError (missing path, bad file), UnknownJointError,
    InvalidInputError (two sources with the same prefix), EmptyPoolError
    (no usable pose at all).
    """
    poses_parts: list[np.ndarray] = []
    ids: list[str] = []
    frames_parts: list[np.ndarray] = []
    source_of: list[np.ndarray] = []
    stats: dict[str, dict[str, int]] = {}
    for s, (fmt, path) in enumerate(sources):
        prefix = source_prefix(fmt, Path(path))
        if prefix in stats:
            raise InvalidInputError(f"two MoCap sources share the id prefix {prefix!r}", prefix=prefix)
        given = bad = 0
        for clip in iter_source(fmt, path):
            finite = np.isfinite(clip.poses).all(axis=(1, 2))
            given += len(finite)
            bad += int((~finite).sum())
            poses_parts.append(clip.poses[finite])
            frames_parts.append(clip.frames[finite])
            ids.extend([clip.id] * int(finite.sum()))
            source_of.append(np.full(int(finite.sum()), s))
        stats[prefix] = {"given": given, "nonfinite": bad, "kept": 0}
    if not ids:
        raise EmptyPoolError("the MoCap sources hold no usable pose", sources=[str(p) for _, p in sources])
    aligned = align_poses(np.concatenate(poses_parts)).astype(np.float32)
    kept = select_distinct_poses(aligned, min_distance_mm, block_size)
    counts = np.bincount(np.concatenate(source_of)[kept], minlength=len(stats))
    for key, n in zip(stats, counts):
        stats[key]["kept"] = int(n)
    return PoseLibrary(poses=aligned[kept], ids=[ids[i] for i in kept],
                       frames=np.concatenate(frames_parts)[kept], stats=stats)
