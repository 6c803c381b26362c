"""3D sources: BVH (CMU rigs) and Human3.6M poses, and the de-duplicated pose library.

Everything this module returns is in LSP-14 order, in millimetres, in the world
frame of camera.py: **z up**, right-handed.

BVH
---
``parse_bvh`` reads the hierarchy and the motion table; ``forward_kinematics``
turns them into joint positions for all frames at once (numpy over frames, a
loop over joints only). Conventions, from the Biovision format as documented by
Meredith & Maddock ("Motion Capture File Formats Explained"):

- A joint's local translation is its ``OFFSET`` plus its position channels (if
  it has any: the root usually does, other joints may too), expressed in the
  parent's frame. Translation applies before rotation whatever the channel
  order.
- The rotation channels are intrinsic Euler angles in degrees, composed in the
  order they are listed: ``Zrotation Xrotation Yrotation`` means
  ``R = Rz @ Rx @ Ry``. Any order, and any subset of the three axes, is read.
- A joint's world position is ``p_parent + R_parent @ t_local`` and its world
  rotation ``R_parent @ R_local``.
- An ``End Site`` becomes a joint without channels named ``"<parent>/end"``
  (see ``skeleton.BVH_END_SITE_SUFFIX``).

``load_bvh`` then picks the rig whose table in ``skeleton.BVH_RIGS`` names
joints that all exist in the file (skeleton.py documents each rig's ``neck``
and ``head_top``, and the End Site added where a rig has no head top), so the
root's name does not matter. It converts lengths to millimetres by the matched
rig's unit (``skeleton.BVH_RIG_MM_PER_UNIT``: the unit is a property of the
exporter, so the table that matched decides it; a caller may override it with
``mm_per_unit``), drops an added calibration T-pose in frame 0 (see
``load_bvh``), and turns the BVH y-up frame into the world z-up frame by the
proper rotation ``(x, y, z)_bvh -> (x, -z, y)`` (``BVH_TO_WORLD``).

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
``build_library`` loads the sources, aligns every pose (``align_poses``) and
keeps the subset of ``select_distinct_poses``: the paper's rule that every kept
pose differs from every other kept pose by at least 5 cm in at least one joint.
"""

from __future__ import annotations

import itertools
import re
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from shared.errors import DataSourceError, EmptyPoolError, InvalidInputError, ShapeError, UnknownJointError
from shared.skeleton import (
    BVH_END_SITE_SUFFIX,
    BVH_RIG_ADDED_END_SITES,
    BVH_RIG_MM_PER_UNIT,
    BVH_RIGS,
    H36M_TO_LSP,
    JOINT_INDEX,
    JOINTS,
    NUM_JOINTS,
    table_to_indices,
    torso_centre,
)

#: (3, 3) proper rotation taking BVH y-up vectors to world z-up vectors:
#: (x, y, z)_bvh -> (x, -z, y)_world.
BVH_TO_WORLD: np.ndarray = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

#: Source formats of ``iter_source`` and ``build_library``.
MOCAP_FORMATS: tuple[str, ...] = ("bvh", "h36m")

H36M_NUM_JOINTS = 32
_H36M_META_KEYS = ("joint_names", "parents", "fps")

_AXES = "XYZ"
_CHANNEL_RE = re.compile(r"^([XYZ])(position|rotation)$", re.IGNORECASE)
_TOKEN_RE = re.compile(r"[{}]|[^\s{}]+")


@dataclass
class BvhSkeleton:
    """The hierarchy of a BVH file.

    names: (J,) joint names in file order (parents come before children); End
        Sites are named ``"<parent>/end"``.
    parents: (J,) int, index of each joint's parent, -1 for a root.
    offsets: (J, 3) float64, OFFSET of each joint in file units, BVH frame.
    channels: (J,) tuple of channel names per joint, e.g. ``("Zrotation",
        "Xrotation", "Yrotation")``; empty for End Sites.
    first_channel: (J,) int, column of each joint's first channel in the motion
        table.
    """

    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[tuple[str, ...]]
    first_channel: np.ndarray

    @property
    def num_channels(self) -> int:
        return int(sum(len(c) for c in self.channels))

    def index(self, name: str) -> int:
        return self.names.index(name)


@dataclass
class BvhMotion:
    """A parsed BVH file: skeleton, motion table (F, C) float64 and frame time (s)."""

    skeleton: BvhSkeleton
    motion: np.ndarray
    frame_time_s: float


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


# --- BVH parsing ----------------------------------------------------------------

class _Tokens:
    """A cursor over the hierarchy's tokens that raises DataSourceError on surprises."""

    def __init__(self, text: str, source: str) -> None:
        self.items = _TOKEN_RE.findall(text)
        self.pos = 0
        self.source = source

    def fail(self, reason: str) -> DataSourceError:
        return DataSourceError(self.source, f"malformed BVH hierarchy: {reason} (token {self.pos})")

    def peek(self) -> str | None:
        return self.items[self.pos] if self.pos < len(self.items) else None

    def next(self) -> str:
        if self.pos >= len(self.items):
            raise self.fail("unexpected end")
        self.pos += 1
        return self.items[self.pos - 1]

    def expect(self, word: str) -> None:
        got = self.next()
        if got.upper() != word.upper():
            raise self.fail(f"expected {word!r}, got {got!r}")

    def floats(self, n: int) -> list[float]:
        try:
            return [float(self.next()) for _ in range(n)]
        except ValueError as exc:
            raise self.fail(str(exc)) from None


def parse_bvh(text: str, source: str = "<bvh>") -> BvhMotion:
    """Parse the text of a BVH file.

    source: a name for error messages (usually the path). Raises
    DataSourceError when the text is not a well-formed BVH file (unknown
    channel, wrong number of motion values, ...).
    """
    split = re.search(r"^\s*MOTION\s*$", text, flags=re.MULTILINE)
    if split is None:
        raise DataSourceError(source, "not a BVH file: no MOTION section")
    skeleton = _parse_hierarchy(_Tokens(text[:split.start()], source))
    motion, frame_time = _parse_motion(text[split.end():], skeleton.num_channels, source)
    return BvhMotion(skeleton, motion, frame_time)


def _parse_hierarchy(tok: _Tokens) -> BvhSkeleton:
    tok.expect("HIERARCHY")
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []

    def joint(parent: int) -> None:
        index = len(names)
        names.append(tok.next())
        parents.append(parent)
        tok.expect("{")
        tok.expect("OFFSET")
        offsets.append(tok.floats(3))
        tok.expect("CHANNELS")
        try:
            count = int(tok.next())
        except ValueError:
            raise tok.fail("channel count is not an integer") from None
        chans = tuple(tok.next() for _ in range(count))
        for c in chans:
            if not _CHANNEL_RE.match(c):
                raise tok.fail(f"unknown channel {c!r} on joint {names[index]!r}")
        channels.append(chans)
        while (word := tok.next()) != "}":
            if word.upper() == "JOINT":
                joint(index)
            elif word.upper() == "END":
                tok.expect("Site")
                tok.expect("{")
                tok.expect("OFFSET")
                names.append(names[index] + BVH_END_SITE_SUFFIX)
                parents.append(index)
                offsets.append(tok.floats(3))
                channels.append(())
                tok.expect("}")
            else:
                raise tok.fail(f"unexpected {word!r} in joint {names[index]!r}")

    while tok.peek() is not None:
        tok.expect("ROOT")
        joint(-1)
    if not names:
        raise tok.fail("no ROOT joint")
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise tok.fail(f"duplicate joint names {dup}")
    counts = np.array([len(c) for c in channels], dtype=np.intp)
    return BvhSkeleton(
        names=names,
        parents=np.array(parents, dtype=np.intp),
        offsets=np.array(offsets, dtype=np.float64),
        channels=channels,
        first_channel=np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.intp),
    )


def _parse_motion(body: str, num_channels: int, source: str) -> tuple[np.ndarray, float]:
    frames_m = re.search(r"Frames:\s*(\d+)", body)
    time_m = re.search(r"Frame\s+Time:\s*(\S+)", body)
    if frames_m is None or time_m is None:
        raise DataSourceError(source, "BVH MOTION section lacks 'Frames:' or 'Frame Time:'")
    num_frames = int(frames_m.group(1))
    try:
        frame_time = float(time_m.group(1))
        values = np.array(body[time_m.end():].split(), dtype=np.float64)
    except ValueError as exc:
        raise DataSourceError(source, f"BVH motion values are not numbers: {exc}") from None
    if values.size != num_frames * num_channels:
        raise DataSourceError(
            source, f"BVH motion has {values.size} values, expected {num_frames} frames x {num_channels} channels")
    if num_frames == 0:
        raise DataSourceError(source, "BVH file has no frames")
    if not frame_time > 0:
        raise DataSourceError(source, f"BVH frame time must be positive, got {frame_time}")
    return values.reshape(num_frames, num_channels), frame_time


def read_bvh(path: str | Path) -> BvhMotion:
    """Read and parse a BVH file; DataSourceError when missing or malformed."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise DataSourceError(str(path), f"cannot read BVH file: {exc.strerror or exc}") from None
    return parse_bvh(text, str(path))


# --- Forward kinematics ------------------------------------------------------------

def joint_rotations(channels: Sequence[str], values: np.ndarray) -> np.ndarray | None:
    """Local rotation matrices of one joint for all frames.

    channels: the joint's channel names; values: (F, len(channels)) degrees and
    file units. Returns (F, 3, 3) float64, or None when the joint has no
    rotation channel (identity).
    """
    cols = [i for i, c in enumerate(channels) if c[1:].lower() == "rotation"]
    if not cols:
        return None
    seq = "".join(channels[i][0].upper() for i in cols)
    # Upper-case axes make scipy compose intrinsically: "ZXY" -> Rz @ Rx @ Ry.
    return Rotation.from_euler(seq, values[:, cols], degrees=True).as_matrix()


def joint_translations(channels: Sequence[str], values: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Local translation of one joint: OFFSET plus its position channels.

    Returns (F, 3) when the joint has position channels, else offset (3,).
    """
    cols = [i for i, c in enumerate(channels) if c[1:].lower() == "position"]
    if not cols:
        return offset
    t = np.broadcast_to(offset, (values.shape[0], 3)).copy()
    for i in cols:
        t[:, _AXES.index(channels[i][0].upper())] += values[:, i]
    return t


def forward_kinematics(bvh: BvhMotion, joints: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World positions and rotations of BVH joints for every frame.

    joints: the joint indices needed (None: all); only they and their
    ancestors are computed, the rest are NaN. Returns (positions (F, J, 3) in
    file units, BVH frame; rotations (F, J, 3, 3)).
    """
    sk = bvh.skeleton
    num_frames, num_joints = bvh.motion.shape[0], len(sk.names)
    needed = np.zeros(num_joints, dtype=bool)
    for j in (range(num_joints) if joints is None else joints):
        while j >= 0 and not needed[j]:
            needed[j] = True
            j = sk.parents[j]
    positions = np.full((num_frames, num_joints, 3), np.nan)
    rotations = np.full((num_frames, num_joints, 3, 3), np.nan)
    eye = np.broadcast_to(np.eye(3), (num_frames, 3, 3))
    for j in np.flatnonzero(needed):
        start = sk.first_channel[j]
        values = bvh.motion[:, start:start + len(sk.channels[j])]
        local_r = joint_rotations(sk.channels[j], values)
        t = joint_translations(sk.channels[j], values, sk.offsets[j])
        p = sk.parents[j]
        if p < 0:
            positions[:, j] = t
            rotations[:, j] = eye if local_r is None else local_r
        else:
            spec = "fij,fj->fi" if t.ndim == 2 else "fij,j->fi"
            positions[:, j] = positions[:, p] + np.einsum(spec, rotations[:, p], t)
            rotations[:, j] = rotations[:, p] if local_r is None else rotations[:, p] @ local_r
    return positions, rotations


# --- BVH -> LSP-14 ----------------------------------------------------------------

def add_end_sites(skeleton: BvhSkeleton, sites: dict[str, Sequence[float]]) -> BvhSkeleton:
    """A copy of skeleton with an End Site ``"<parent>/end"`` added per entry.

    sites: {parent joint name: OFFSET (3,) in file units, parent's frame}.
    Parents absent from the skeleton, and parents that already have an End
    Site of that name, are left alone.
    """
    names, parents = list(skeleton.names), list(skeleton.parents)
    offsets, channels = list(skeleton.offsets), list(skeleton.channels)
    for parent, offset in sites.items():
        if parent in skeleton.names and parent + BVH_END_SITE_SUFFIX not in names:
            names.append(parent + BVH_END_SITE_SUFFIX)
            parents.append(skeleton.names.index(parent))
            offsets.append(np.asarray(offset, dtype=np.float64))
            channels.append(())
    first = np.concatenate([skeleton.first_channel,
                            np.full(len(names) - len(skeleton.names), skeleton.num_channels)])
    return BvhSkeleton(names, np.array(parents, dtype=np.intp), np.array(offsets, dtype=np.float64),
                       channels, first.astype(np.intp))


def match_bvh_rig(joint_names: Sequence[str], source: str = "<bvh>") -> str:
    """Name of the first rig in ``skeleton.BVH_RIGS`` whose joints all exist.

    joint_names: the file's joint names (End Sites included, as
    ``"<parent>/end"``); the rig's added End Sites
    (``skeleton.BVH_RIG_ADDED_END_SITES``) count as present when their parent
    is. Raises UnknownJointError naming, per rig, the joints the file lacks
    (an added End Site is reported as its missing parent).
    """
    present = set(joint_names)
    missing: dict[str, list[str]] = {}
    for rig, table in BVH_RIGS.items():
        added = {p + BVH_END_SITE_SUFFIX: p for p in BVH_RIG_ADDED_END_SITES.get(rig, {})}
        lack = sorted({added.get(n, n) for n in table.values()} - present)
        if not lack:
            return rig
        missing[rig] = lack
    detail = "; ".join(f"rig {rig!r} lacks {lack}" for rig, lack in missing.items())
    raise UnknownJointError(f"{source}: no BVH rig table matches its joints: {detail}",
                            source=source, missing=missing)


def bvh_to_lsp(bvh: BvhMotion, rig: str, mm_per_unit: float) -> np.ndarray:
    """LSP-14 joint positions of every frame of a parsed BVH.

    rig: a key of ``skeleton.BVH_RIGS`` that matches the file (see
    ``match_bvh_rig``); mm_per_unit: millimetres per file length unit.
    Returns (F, 14, 3) float64 mm, world frame (z up), for all frames.
    """
    skeleton = add_end_sites(bvh.skeleton, BVH_RIG_ADDED_END_SITES.get(rig, {}))
    index = [skeleton.index(name) for name in (BVH_RIGS[rig][n] for n in JOINTS)]
    positions, _ = forward_kinematics(BvhMotion(skeleton, bvh.motion, bvh.frame_time_s), index)
    return (positions[:, index] * mm_per_unit) @ BVH_TO_WORLD.T


def is_tpose(poses: np.ndarray, max_tilt_deg: float = 20.0, min_straightness: float = 0.9) -> np.ndarray:
    """Which poses hold both arms straight out sideways (a calibration T-pose).

    poses: (N, 14, 3) mm, world frame (z up). A T-pose has the wrist-to-wrist
    line within max_tilt_deg of horizontal and at least min_straightness times
    the length of the chain wrist-elbow-shoulder-shoulder-elbow-wrist (arms
    straight and in line). Returns (N,) bool.
    """
    j = JOINT_INDEX
    chain = [j[n] for n in ("l_wrist", "l_elbow", "l_shoulder", "r_shoulder", "r_elbow", "r_wrist")]
    length = np.linalg.norm(np.diff(poses[:, chain], axis=1), axis=-1).sum(axis=1)
    span = poses[:, j["l_wrist"]] - poses[:, j["r_wrist"]]
    span_len = np.linalg.norm(span, axis=-1)
    level = np.abs(span[:, 2]) <= np.sin(np.deg2rad(max_tilt_deg)) * span_len
    return level & (span_len >= min_straightness * length)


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

def align_poses(poses: np.ndarray) -> np.ndarray:
    """Torso-centre poses and turn them about z so the hips line points along +x.

    poses: (N, 14, 3) mm, world frame (z up). Returns (N, 14, 3) float64 with
    the torso centre at the origin and ``l_hip - r_hip`` along +x (in the xy
    plane), so that the person faces -y: towards the camera at azimuth 0. Only
    the heading is removed (no tilt), and views are drawn uniformly in azimuth
    later, so this loses nothing; it makes poses that differ only in heading
    count as the same pose.
    """
    if poses.ndim != 3 or poses.shape[1:] != (NUM_JOINTS, 3):
        raise ShapeError("poses", ("N", NUM_JOINTS, 3), poses.shape)
    centred = poses - torso_centre(poses)[:, None, :]
    hips = centred[:, JOINT_INDEX["l_hip"]] - centred[:, JOINT_INDEX["r_hip"]]
    angle = -np.arctan2(hips[:, 1], hips[:, 0])
    c, s = np.cos(angle), np.sin(angle)
    out = centred.copy()
    out[..., 0] = c[:, None] * centred[..., 0] - s[:, None] * centred[..., 1]
    out[..., 1] = s[:, None] * centred[..., 0] + c[:, None] * centred[..., 1]
    return out


def _close_pairs(poses: np.ndarray, i: np.ndarray, j: np.ndarray, radius: float) -> np.ndarray:
    """(P,) bool: do poses[i[p]] and poses[j[p]] have every joint closer than radius (mm)?"""
    close = np.empty(len(i), dtype=bool)
    step = 1 << 16  # bounds the (step, 14, 3) temporary
    for s in range(0, len(i), step):
        d = poses[i[s:s + step]] - poses[j[s:s + step]]
        close[s:s + step] = np.einsum("pjk,pjk->pj", d, d).max(axis=1) < radius * radius
    return close


def _flatten_neighbours(lists: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(query index, neighbour index) arrays from cKDTree.query_ball_point's lists."""
    lengths = np.fromiter((len(x) for x in lists), dtype=np.intp, count=len(lists))
    qi = np.repeat(np.arange(len(lists)), lengths)
    ni = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.intp, count=int(lengths.sum()))
    return qi, ni


def select_distinct_poses(poses: np.ndarray, min_distance_mm: float = 50.0, block_size: int = 2048,
                          index_dims: int = 8) -> np.ndarray:
    """Greedy subset in which every two poses differ by >= min_distance_mm at some joint.

    poses: (N, 14, 3) mm, already aligned (see ``align_poses``). Poses are taken
    in order: a pose is kept unless an already kept pose has *every* joint
    closer than min_distance_mm (Euclidean, per joint) to it. Hence for every
    kept pair the largest per-joint distance is >= min_distance_mm, and every
    dropped pose lies within min_distance_mm, at all joints, of a kept pose
    (the subset is maximal). Returns the kept indices (K,), increasing.

    Speed (exact result, not approximate): two poses can only be close if each
    of their coordinates differs by at most the radius, so a kd-tree with the
    Chebyshev metric over the ``index_dims`` coordinates of largest variance
    (of the 42) finds a superset of the close pairs cheaply, and the exact
    per-joint test runs on those candidates only. Poses go in blocks of
    block_size: a block is first tested against the poses kept from earlier
    blocks (in a few kd-trees whose sizes grow geometrically, so each kept pose
    is re-indexed O(log N) times), then greedily within itself.
    Raises ShapeError, and InvalidInputError for non-finite poses.
    """
    if poses.ndim != 3 or poses.shape[1:] != (NUM_JOINTS, 3):
        raise ShapeError("poses", ("N", NUM_JOINTS, 3), poses.shape)
    if not np.all(np.isfinite(poses)):
        raise InvalidInputError("poses contain NaN or inf; drop them before selection")
    if not min_distance_mm > 0:
        raise InvalidInputError(f"min_distance_mm must be positive, got {min_distance_mm}")
    if len(poses) == 0:
        return np.empty(0, dtype=np.intp)
    poses = np.asarray(poses, dtype=np.float64)
    flat = poses.reshape(len(poses), -1)
    keys = flat[:, np.sort(np.argsort(-flat.var(axis=0), kind="stable")[:max(1, index_dims)])]
    r = float(min_distance_mm)
    forest: list[tuple[cKDTree, np.ndarray]] = []  # (tree, kept pose indices), sizes decreasing
    kept_all: list[np.ndarray] = []
    for start in range(0, len(poses), block_size):
        block = np.arange(start, min(start + block_size, len(poses)))
        alive = np.ones(len(block), dtype=bool)
        for tree, members in forest:
            cand = block[alive]
            if not len(cand):
                break
            qi, ni = _flatten_neighbours(tree.query_ball_point(keys[cand], r, p=np.inf))
            close = _close_pairs(poses, cand[qi], members[ni], r)
            alive[cand[np.unique(qi[close])] - start] = False
        kept = _select_within_block(poses, keys, block[alive], r)
        kept_all.append(kept)
        if len(kept):
            forest.append((cKDTree(keys[kept]), kept))
            while len(forest) > 1 and 2 * len(forest[-1][1]) > len(forest[-2][1]):
                merged = np.concatenate([forest[-2][1], forest[-1][1]])
                forest[-2:] = [(cKDTree(keys[merged]), merged)]
    return np.sort(np.concatenate(kept_all))


def _select_within_block(poses: np.ndarray, keys: np.ndarray, idx: np.ndarray, r: float) -> np.ndarray:
    """Greedy selection among poses[idx] alone, in order; returns the kept subset of idx."""
    if len(idx) < 2:
        return idx
    pairs = cKDTree(keys[idx]).query_pairs(r, p=np.inf, output_type="ndarray")
    if len(pairs):
        pairs = pairs[_close_pairs(poses, idx[pairs[:, 0]], idx[pairs[:, 1]], r)]
    if not len(pairs):
        return idx
    lo, hi = pairs.min(axis=1), pairs.max(axis=1)
    order = np.argsort(lo, kind="stable")
    lo, hi = lo[order], hi[order]
    bounds = np.searchsorted(lo, np.arange(len(idx) + 1))
    dropped = np.zeros(len(idx), dtype=bool)
    for i in np.unique(lo):  # ascending: a pose still standing here is kept
        if not dropped[i]:
            dropped[hi[bounds[i]:bounds[i + 1]]] = True
    return idx[~dropped]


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
