"""Pictures for people: 2D skeleton overlays, 3D pose views and contact sheets.

All functions take and return BGR uint8 images (H, W, 3); they never write
files.
"""

from __future__ import annotations

import cv2
import numpy as np

from shared.camera import rotation_world_to_camera
from shared.skeleton import JOINTS, LIMBS

# Person's right in red-ish, left in blue-ish, centre in green (BGR).
_RIGHT, _LEFT, _CENTRE = (60, 60, 230), (230, 140, 40), (60, 200, 60)


def _limb_colour(a: int, b: int) -> tuple[int, int, int]:
    names = JOINTS[a] + JOINTS[b]
    if "r_" in names and "l_" not in names:
        return _RIGHT
    if "l_" in names and "r_" not in names:
        return _LEFT
    return _CENTRE


def draw_skeleton(image: np.ndarray, pose_2d: np.ndarray, visible: np.ndarray | None = None,
                  thickness: int = 2) -> np.ndarray:
    """Draw an LSP-14 skeleton on a copy of ``image``.

    pose_2d: (14, 2) px in the image frame; visible: (14,) bool or None (all).
    Limbs with an occluded end are drawn thin.
    """
    out = image.copy()
    vis = np.ones(len(JOINTS), bool) if visible is None else np.asarray(visible, bool)
    pts = np.round(pose_2d).astype(int)
    for a, b in LIMBS:
        cv2.line(out, tuple(pts[a]), tuple(pts[b]), _limb_colour(a, b),
                 thickness if vis[a] and vis[b] else 1, cv2.LINE_AA)
    for j, (u, v) in enumerate(pts):
        cv2.circle(out, (int(u), int(v)), thickness + 1, (255, 255, 255) if vis[j] else (128, 128, 128), -1,
                   cv2.LINE_AA)
    return out


def draw_pose_3d(pose_3d: np.ndarray, size: int = 160, azimuth_deg: float = 0.0,
                 elevation_deg: float = 15.0, label: str = "") -> np.ndarray:
    """A small orthographic view of a camera-frame 3D pose.

    pose_3d: (14, 3) mm, camera frame (x right, y down, z forward), torso-centred.
    The view turns the pose by ``azimuth_deg`` about the camera's vertical axis
    (0 = as the camera sees it, 90 = from the side). Returns (size, size, 3).
    """
    # Camera frame -> a z-up frame so that the shared view rotation applies.
    to_world = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    view = rotation_world_to_camera(azimuth_deg, elevation_deg) @ to_world
    pts = pose_3d @ view.T
    extent = max(float(np.abs(pts[:, :2]).max()), 1.0)
    scale = 0.42 * size / extent
    uv = pts[:, :2] * scale + size / 2.0
    canvas = np.full((size, size, 3), 245, np.uint8)
    out = draw_skeleton(canvas, uv, thickness=2)
    if label:
        cv2.putText(out, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (30, 30, 30), 1, cv2.LINE_AA)
    return out


def tile_images(images: list[np.ndarray], columns: int, pad: int = 2) -> np.ndarray:
    """Tile equally sized (H, W, 3) images into a grid, row by row, on white."""
    if not images:
        raise ValueError("no images to tile")
    h, w = images[0].shape[:2]
    rows = -(-len(images) // columns)
    sheet = np.full((rows * (h + pad) + pad, columns * (w + pad) + pad, 3), 255, np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, columns)
        y, x = pad + r * (h + pad), pad + c * (w + pad)
        sheet[y:y + h, x:x + w] = im
    return sheet


def contact_sheet(images: list[np.ndarray], poses_2d: list[np.ndarray], columns: int = 4) -> np.ndarray:
    """Samples with their 2D skeletons drawn, tiled into one picture.

    images: equally sized (H, W, 3) uint8; poses_2d: matching (14, 2) px.
    """
    return tile_images([draw_skeleton(im, p) for im, p in zip(images, poses_2d)], columns)
