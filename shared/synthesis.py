"""synthesize(): one MoCap pose under one camera -> one photorealistic sample.

(Stub of the shared types; the engine is being written.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.camera import Camera


@dataclass
class Sample:
    """One synthetic training sample.

    image: (220, 220, 3) uint8 BGR.
    pose_2d: (14, 2) float32 px in the 220x220 frame.
    pose_3d: (14, 3) float32 mm, camera frame, torso-centred.
    visibility: (14,) bool.
    camera: the view, with 220-box intrinsics (project_points(pose_3d) == pose_2d).
    source_ids: 14 pool entry ids, the image used for each joint's match.
    mocap_id: id of the MoCap sequence; frame: frame index in it.
    """

    image: np.ndarray
    pose_2d: np.ndarray
    pose_3d: np.ndarray
    visibility: np.ndarray
    camera: Camera
    source_ids: list[str]
    mocap_id: str
    frame: int

    def label(self) -> dict:
        """The JSON label stored next to the image in a shard (DESIGN.md)."""
        return {
            "pose_2d": np.round(self.pose_2d.astype(float), 4).tolist(),
            "pose_3d": np.round(self.pose_3d.astype(float), 3).tolist(),
            "visibility": [int(v) for v in self.visibility],
            "camera": self.camera.to_dict(),
            "mocap": {"id": self.mocap_id, "frame": int(self.frame)},
            "source_ids": list(self.source_ids),
        }
