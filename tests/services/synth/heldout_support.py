"""A tiny Human3.6M-format subject and the held-out shard made from it, for the held-out tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from services.synth.heldout import main
from shared.mocap import H36M_NUM_JOINTS
from shared.skeleton import H36M_TO_LSP, JOINT_INDEX, JOINTS
from tests.support import FIXTURES

LSP_FIXTURE = FIXTURES / "synth" / "lsp"
#: The photos of the fixture that the tiny shard may use (the others stand for training photos).
INCLUDED_IDS = ["lsp/im00001", "lsp/im00003", "lsp/im00004", "lsp/im00006", "lsp/im00008"]

#: A person standing, LSP-14 order, mm, world frame (x to the person's left, z up), torso centre near 0.
STANDING = np.array([
    [-100, 0, -850], [-100, -20, -450], [-100, 0, -50], [100, 0, -50], [100, -20, -450], [100, 0, -850],
    [-260, 60, -60], [-230, 0, 200], [-180, 0, 450], [180, 0, 450], [230, 0, 200], [260, 60, -60],
    [0, 0, 500], [0, 0, 760]], np.float64)


def arms_up() -> np.ndarray:
    pose = STANDING.copy()
    for side in "rl":
        sign = -1 if side == "r" else 1
        pose[JOINT_INDEX[f"{side}_elbow"]] = (sign * 200, 0, 720)
        pose[JOINT_INDEX[f"{side}_wrist"]] = (sign * 220, 0, 980)
    return pose


def knee_up() -> np.ndarray:
    pose = STANDING.copy()
    pose[JOINT_INDEX["r_knee"]] = (-100, -400, -150)
    pose[JOINT_INDEX["r_ankle"]] = (-100, -380, -550)
    return pose


#: The tiny subject's sequences: each a pose held for 3 frames (one pose each under the 5 cm rule).
SEQUENCES = {"directions_1": STANDING, "greeting_1": arms_up(), "walking_1": knee_up()}


def write_h36m_subject(path: Path, sequences: dict[str, np.ndarray], frames: int = 3) -> Path:
    """An H3.6M-format npz (32 joints, mm, z up) holding each LSP-14 pose for ``frames`` frames."""
    arrays = {}
    for key, pose in sequences.items():
        full = np.zeros((frames, H36M_NUM_JOINTS, 3), np.float32)
        for name in JOINTS:
            full[:, H36M_TO_LSP[name]] = pose[JOINT_INDEX[name]]
        arrays[key] = full
    names = np.array([f"joint{j}" for j in range(H36M_NUM_JOINTS)])
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, joint_names=names, parents=np.full(H36M_NUM_JOINTS, -1), fps=np.array(10.0), **arrays)
    return path


def build_tiny_heldout(root: Path, num_poses: int = 3, seed: int = 1) -> dict[str, Path]:
    """A subject S9 of ``SEQUENCES``, an id list of ``INCLUDED_IDS`` and the held-out shard made from them.

    Returns {"subject", "ids", "shard"} paths (the shard in 2 shards of <= 2 samples).
    """
    subject = write_h36m_subject(root / "h36m" / "S9.npz", SEQUENCES)
    ids = root / "heldout_ids.json"
    ids.write_text(json.dumps({"ids": INCLUDED_IDS}))
    shard = root / "heldout3d"
    code = main(["--mocap", f"h36m:{subject}", "--images", f"lsp:{LSP_FIXTURE}", "--include-ids", str(ids),
                 "--num-poses", str(num_poses), "--seed", str(seed), "--shard-size", "2", "--out", str(shard)])
    assert code == 0
    return {"subject": subject, "ids": ids, "shard": shard}
