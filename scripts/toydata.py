"""A tiny synthetic shard set whose images a CNN can learn: drawn stick figures.

Four distinct 3D poses (standing, both arms up, T-pose, right arm up), each
seen from a near-frontal random view with joint noise, projected with
``camera.view_pose`` and drawn with ``render.draw_skeleton`` on a dark noisy
background. The labels are real ``Sample.label()`` dicts. Shared by the train
tests and ``benchmarks/train_bench.py``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shared.camera import view_pose
from shared.render import draw_skeleton
from shared.shards import ShardWriter, encode_jpeg
from shared.skeleton import JOINT_INDEX
from shared.synthesis import Sample

# World frame (mm, z up); the person faces the camera at azimuth 0 (so the
# person's right is on the image's left, at negative x).
_STAND = {
    "r_ankle": (-100, 0, 0), "r_knee": (-100, 0, 450), "r_hip": (-100, 0, 900), "l_hip": (100, 0, 900),
    "l_knee": (100, 0, 450), "l_ankle": (100, 0, 0), "r_wrist": (-260, 0, 800), "r_elbow": (-230, 0, 1100),
    "r_shoulder": (-200, 0, 1400), "l_shoulder": (200, 0, 1400), "l_elbow": (230, 0, 1100),
    "l_wrist": (260, 0, 800), "neck": (0, 0, 1460), "head_top": (0, 0, 1720),
}
_CHANGES = {
    "stand": {},
    "arms_up": {"r_elbow": (-230, 0, 1700), "r_wrist": (-250, 0, 1980), "l_elbow": (230, 0, 1700),
                "l_wrist": (250, 0, 1980)},
    "t_pose": {"r_elbow": (-480, 0, 1400), "r_wrist": (-760, 0, 1400), "l_elbow": (480, 0, 1400),
               "l_wrist": (760, 0, 1400)},
    "right_arm_up": {"r_elbow": (-230, 0, 1700), "r_wrist": (-250, 0, 1980)},
}
POSE_NAMES = tuple(_CHANGES)


def base_poses() -> np.ndarray:
    """(4, 14, 3) mm world poses, in POSE_NAMES order."""
    out = np.zeros((len(_CHANGES), 14, 3))
    for k, changes in enumerate(_CHANGES.values()):
        for name, xyz in {**_STAND, **changes}.items():
            out[k, JOINT_INDEX[name]] = xyz
    return out


def make_sample(rng: np.random.Generator, pose_class: int, index: int) -> Sample:
    """One toy sample of the given base pose."""
    world = base_poses()[pose_class] + rng.normal(0, 25, (14, 3))
    pose_3d, pose_2d, camera = view_pose(world, rng.uniform(-20, 20), rng.uniform(-10, 10), rng.uniform(4000, 8000))
    background = rng.integers(0, 60, (220, 220, 3), dtype=np.uint8)
    image = draw_skeleton(background, pose_2d, thickness=4)
    return Sample(image, pose_2d.astype(np.float32), pose_3d.astype(np.float32), np.ones(14, bool), camera,
                  [f"toy/{pose_class}"] * 14, f"toy-{POSE_NAMES[pose_class]}", index)


def write_toy_shards(folder: Path, num_samples: int = 64, num_shards: int = 4, seed: int = 0) -> list[Path]:
    """Write ``num_samples`` toy samples (classes in turn) into ``num_shards`` shards; returns them."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    paths = [folder / f"shard-{s:05d}.tar" for s in range(num_shards)]
    per = -(-num_samples // num_shards)
    i = 0
    for path in paths:
        with ShardWriter(path) as writer:
            for _ in range(per):
                if i == num_samples:
                    break
                sample = make_sample(rng, i % len(POSE_NAMES), i)
                writer.write(f"{i:06d}", encode_jpeg(sample.image), sample.label())
                i += 1
    return paths
