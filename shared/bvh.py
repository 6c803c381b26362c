"""BVH files (CMU rigs): the hierarchy and motion table, forward kinematics, and LSP-14 joints from a rig.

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

``match_bvh_rig`` picks the rig whose table in ``skeleton.BVH_RIGS`` names
joints that all exist in the file, and ``bvh_to_lsp`` gives its LSP-14 poses
in mm in the world z-up frame (``BVH_TO_WORLD``). Non-finite channel values
are passed through: the joints that depend on them are non-finite in that
frame. ``shared.mocap.load_bvh`` puts these together into a clip.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from shared.errors import DataSourceError, UnknownJointError
from shared.skeleton import (
    BVH_END_SITE_SUFFIX,
    BVH_RIG_ADDED_END_SITES,
    BVH_RIGS,
    JOINT_INDEX,
    JOINTS,
)

#: (3, 3) proper rotation taking BVH y-up vectors to world z-up vectors:
#: (x, y, z)_bvh -> (x, -z, y)_world.
BVH_TO_WORLD: np.ndarray = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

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


# --- Parsing ----------------------------------------------------------------------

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
