"""The labels of the shard samples: their ids, their train/validation split and their arrays.

A sample is in validation when a hash of its ``mocap`` id and frame falls
below ``val_fraction``, so all views of one 3D pose are on the same side; a
label without a ``mocap`` entry is split by its sample key (see
``services.train.data``).
"""

from __future__ import annotations

import hashlib
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.errors import InvalidInputError
from shared.shards import iter_shard
from shared.skeleton import NUM_JOINTS


def sample_id(shard: Path, key: str) -> str:
    """Stable id of a shard sample: ``{folder name}/{shard stem}/{key}``.

    The folder keeps apart the samples of two folders with a shard of the same
    name (``lifted/shard-00000.tar`` and ``shards/shard-00000.tar``).
    """
    return f"{shard.parent.name}/{shard.stem}/{key}"


def split_fraction(label: dict, key: str) -> float:
    """A number in [0, 1) fixed by the sample's MoCap pose (or its key when absent)."""
    mocap = label.get("mocap") if isinstance(label, dict) else None
    token = f"{mocap.get('id')}#{mocap.get('frame')}" if isinstance(mocap, dict) else f"key:{key}"
    digest = hashlib.blake2b(token.encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big") / 2.0 ** 64


def in_split(label: dict, key: str, split: str, val_fraction: float) -> bool:
    """Whether a sample belongs to ``split`` ("train", "val" or "all")."""
    if split == "all":
        return True
    is_val = split_fraction(label, key) < val_fraction
    return is_val if split == "val" else not is_val


def parse_label(label: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The arrays of a shard label.

    Returns (pose_2d (14, 2) float32 px in the 220 box, pose_3d (14, 3)
    float32 mm camera frame torso-centred, visible (14,) bool). Raises
    InvalidInputError naming the bad field.
    """
    try:
        pose_2d = np.asarray(label["pose_2d"], np.float32)
        pose_3d = np.asarray(label["pose_3d"], np.float32)
        visible = np.asarray(label["visibility"]).astype(bool)
    except (KeyError, TypeError, ValueError) as e:
        raise InvalidInputError(f"label lacks or has a malformed field: {e}") from e
    for name, arr, shape in (("pose_2d", pose_2d, (NUM_JOINTS, 2)), ("pose_3d", pose_3d, (NUM_JOINTS, 3)),
                             ("visibility", visible, (NUM_JOINTS,))):
        if arr.shape != shape:
            raise InvalidInputError(f"label {name}: expected shape {shape}, got {arr.shape}")
    if not (np.all(np.isfinite(pose_2d)) and np.all(np.isfinite(pose_3d))):
        raise InvalidInputError("label pose contains NaN or inf")
    return pose_2d, pose_3d, visible


@dataclass
class LabelSet:
    """The labels of one split, read without decoding images.

    ids: N sample ids; poses_2d (N, 14, 2) px; poses_3d (N, 14, 3) mm;
    visible (N, 14) bool.
    """

    ids: list[str]
    poses_2d: np.ndarray
    poses_3d: np.ndarray
    visible: np.ndarray


def read_labels(shards: Sequence[Path], split: str = "train", val_fraction: float = 0.0,
                errors: dict[str, int] | None = None) -> LabelSet:
    """Read the labels of a split (for k-means and the mean-pose baseline).

    Bad shards and samples are skipped and counted into ``errors``.
    """
    counter: Counter = Counter()
    ids, p2, p3, vis = [], [], [], []
    for shard in shards:
        for key, _, label in iter_shard(shard, counter):
            if not in_split(label, key, split, val_fraction):
                continue
            try:
                a, b, c = parse_label(label)
            except InvalidInputError:
                counter["bad_label"] += 1
                continue
            ids.append(sample_id(shard, key))
            p2.append(a)
            p3.append(b)
            vis.append(c)
    if errors is not None:
        for k, v in counter.items():
            errors[k] = errors.get(k, 0) + v
    n = len(ids)
    return LabelSet(ids, np.array(p2, np.float32).reshape(n, NUM_JOINTS, 2),
                    np.array(p3, np.float32).reshape(n, NUM_JOINTS, 3),
                    np.array(vis, bool).reshape(n, NUM_JOINTS))
