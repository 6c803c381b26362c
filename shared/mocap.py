"""3D sources: BVH (CMU rigs) and Human3.6M poses, and the de-duplicated pose library.

(Stub of the shared type; the loaders are being written.)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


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
