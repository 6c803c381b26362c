"""Virtual cameras, perspective projection and the 220x220 normalisation box.

Frames and units:
- World (MoCap) frame: millimetres, **z up**, torso centre at the origin.
- Camera frame: millimetres, x right, y down, z forward (optical axis).
  The camera-oriented 3D pose is the world pose rotated into the camera frame;
  it stays torso-centred (the torso centre is the camera-frame origin).
- Image: pixels. A synthetic pose is projected with the torso centre at depth
  ``distance_mm`` in front of the camera:
  ``u = focal_px * x / (z + distance_mm) + cx``, same for v with y and cy.
  The stored intrinsics (focal_px, cx, cy) are those of the 220x220
  normalisation box, so ``project_points(pose_3d, camera)`` reproduces the
  stored pose_2d directly.

Views (docs/design.md): azimuth uniform in [0, 360) degrees about the world up
axis, elevation uniform in [-45, 45] degrees (positive: camera above the
person, looking down).

Choice where the paper is silent: the camera distance is uniform in
[DISTANCE_RANGE_MM] and the raw focal length is ``RAW_FOCAL_PX``; only their
ratio to the person's size matters after normalisation, and the distance sets
the amount of perspective.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from shared.errors import InvalidInputError, ShapeError
from shared.skeleton import NUM_JOINTS, torso_centre

CROP_SIZE = 220
BOX_SCALE = 1.4
DISTANCE_RANGE_MM = (4000.0, 8000.0)
RAW_FOCAL_PX = 1000.0
ELEVATION_RANGE_DEG = (-45.0, 45.0)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera looking at the torso centre.

    azimuth_deg, elevation_deg: viewing direction (degrees, see module doc).
    distance_mm: depth of the torso centre in the camera frame.
    focal_px, cx, cy: intrinsics in the 220x220 normalisation box (pixels).
    """

    azimuth_deg: float
    elevation_deg: float
    distance_mm: float
    focal_px: float
    cx: float
    cy: float

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        return cls(**{k: float(d[k]) for k in cls.__dataclass_fields__})


def sample_views(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Draw n random views.

    Returns (azimuth_deg (n,), elevation_deg (n,), distance_mm (n,)), float64.
    """
    azimuth = rng.uniform(0.0, 360.0, n)
    elevation = rng.uniform(*ELEVATION_RANGE_DEG, n)
    distance = rng.uniform(*DISTANCE_RANGE_MM, n)
    return azimuth, elevation, distance


def rotation_world_to_camera(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """(3, 3) rotation taking world vectors (z up) to camera vectors (y down).

    At azimuth 0 and elevation 0 the camera looks along world +y; increasing
    azimuth turns the camera counter-clockwise around the person (seen from
    above); positive elevation raises it and tilts it down.
    """
    a, e = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    # Turn the world so that the viewing direction becomes +y.
    rz = np.array([[np.cos(a), np.sin(a), 0.0], [-np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    # World (x, y, z-up) -> camera (x right, y down, z forward) at elevation 0.
    base = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    # Tilt about the camera x axis: looking down from above by e.
    rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(e), -np.sin(e)], [0.0, np.sin(e), np.cos(e)]])
    return rx @ base @ rz


def project_points(points_3d: np.ndarray, camera: Camera) -> np.ndarray:
    """Perspective projection of camera-frame, torso-centred points.

    points_3d: (..., 3) mm in the camera frame. Returns (..., 2) px.
    """
    z = points_3d[..., 2] + camera.distance_mm
    u = camera.focal_px * points_3d[..., 0] / z + camera.cx
    v = camera.focal_px * points_3d[..., 1] / z + camera.cy
    return np.stack([u, v], axis=-1)


def normalisation_box(pose_2d: np.ndarray, visible: np.ndarray | None = None) -> tuple[float, float, float]:
    """The normalisation box (docs/design.md) of one 2D pose.

    pose_2d: (14, 2) px; visible: (14,) bool or None (all). Returns
    (centre_x, centre_y, side) in px: a square centred on the bounding box of
    the visible joints, with side BOX_SCALE times its longer side.
    """
    pts = pose_2d if visible is None else pose_2d[np.asarray(visible, bool)]
    if len(pts) < 2:
        raise InvalidInputError("normalisation box needs at least 2 visible joints")
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    side = BOX_SCALE * float(np.max(hi - lo))
    if not np.isfinite(side) or side <= 0:
        raise InvalidInputError("degenerate 2D pose: zero-sized bounding box")
    centre = (lo + hi) / 2.0
    return float(centre[0]), float(centre[1]), side


def box_to_crop_affine(centre_x: float, centre_y: float, side: float, size: int = CROP_SIZE) -> np.ndarray:
    """(2, 3) affine taking image px to crop px for a square box of the given side."""
    s = size / side
    return np.array([[s, 0.0, size / 2.0 - s * centre_x], [0.0, s, size / 2.0 - s * centre_y]])


def zoom_affine(width: int, height: int, scale: float, dx: float = 0.0, dy: float = 0.0) -> np.ndarray:
    """(2, 3) affine of a width x height image (px): zoom by ``scale`` about its centre pixel
    ((width - 1) / 2, (height - 1) / 2), then move the content by (dx, dy) px."""
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    return np.array([[scale, 0.0, cx * (1 - scale) + dx], [0.0, scale, cy * (1 - scale) + dy]])


def apply_affine(points: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """Apply a (2, 3) affine to (..., 2) points."""
    return points @ affine[:, :2].T + affine[:, 2]


def crop_to_box(image: np.ndarray, centre_x: float, centre_y: float, side: float,
                size: int = CROP_SIZE) -> np.ndarray:
    """Cut the square box out of an image and resize it to size x size.

    Pixels of the box that fall outside the image are black (zero).
    """
    affine = box_to_crop_affine(centre_x, centre_y, side, size)
    return cv2.warpAffine(image, affine, (size, size), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def view_pose(pose_world: np.ndarray, azimuth_deg: float, elevation_deg: float,
              distance_mm: float) -> tuple[np.ndarray, np.ndarray, Camera]:
    """Look at one MoCap pose from one virtual view.

    pose_world: (14, 3) mm, world frame (z up); need not be torso-centred.
    Returns (pose_3d (14, 3) mm camera frame torso-centred, pose_2d (14, 2) px
    in the 220 normalisation box, the Camera with 220-box intrinsics), such
    that ``project_points(pose_3d, camera) == pose_2d``.
    """
    if pose_world.shape != (NUM_JOINTS, 3):
        raise ShapeError("pose_world", (NUM_JOINTS, 3), pose_world.shape)
    if not np.all(np.isfinite(pose_world)):
        raise InvalidInputError("pose_world contains NaN or inf")
    rot = rotation_world_to_camera(azimuth_deg, elevation_deg)
    pose_3d = (pose_world - torso_centre(pose_world)) @ rot.T
    raw = Camera(azimuth_deg, elevation_deg, distance_mm, RAW_FOCAL_PX, 0.0, 0.0)
    raw_2d = project_points(pose_3d, raw)
    affine = box_to_crop_affine(*normalisation_box(raw_2d))
    scale = affine[0, 0]
    camera = Camera(float(azimuth_deg), float(elevation_deg), float(distance_mm),
                    float(RAW_FOCAL_PX * scale), float(affine[0, 2]), float(affine[1, 2]))
    return pose_3d, project_points(pose_3d, camera), camera


def roll_view(pose_2d: np.ndarray, pose_3d: np.ndarray, roll_deg: float,
              size: int = CROP_SIZE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roll a view's camera about its optical axis, then re-normalise the box.

    pose_2d: (14, 2) px in a normalisation box made from all 14 joints (as
    ``view_pose`` makes it); pose_3d: (14, 3) mm, camera frame; roll_deg:
    angle in degrees (positive turns the picture clockwise on screen, since y
    points down). Returns (pose_2d (14, 2) px in the new box, pose_3d (14, 3)
    mm in the rolled camera frame, affine (2, 3) taking old-box px to new-box
    px, to warp the image with).

    Exact for the pinhole camera: a roll turns the image about the principal
    point, and since the normalisation box is made from the joints alone, the
    re-normalised result does not depend on the point the image is turned
    about; here it is the box centre.
    """
    if pose_2d.shape != (NUM_JOINTS, 2) or pose_3d.shape != (NUM_JOINTS, 3):
        raise ShapeError("pose_2d/pose_3d", ((NUM_JOINTS, 2), (NUM_JOINTS, 3)), (pose_2d.shape, pose_3d.shape))
    a = np.deg2rad(roll_deg)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    centre = np.full(2, (size - 1) / 2.0)
    turn = np.hstack([rot, (centre - rot @ centre)[:, None]])
    affine = box_to_crop_affine(*normalisation_box(apply_affine(pose_2d, turn)), size=size)
    # Compose: first turn, then normalise.
    affine = np.hstack([affine[:, :2] @ rot, (affine[:, :2] @ turn[:, 2] + affine[:, 2])[:, None]])
    rolled_3d = np.asarray(pose_3d, np.float64).copy()
    rolled_3d[:, :2] = rolled_3d[:, :2] @ rot.T
    return apply_affine(np.asarray(pose_2d, np.float64), affine), rolled_3d, affine


def weak_perspective_fit(poses_3d: np.ndarray, poses_2d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The scaled orthographic camera that best maps each 3D pose onto its 2D pose.

    poses_3d: (..., 14, 3) mm, camera frame; poses_2d: (..., 14, 2) px.
    Returns (scale (...,) px per mm, offset (..., 2) px), the least-squares
    solution of ``scale * X[:, :2] + offset = u`` over the joints (closed
    form: the centred 2D pose regressed on the centred x, y of the 3D pose).
    """
    xy = np.asarray(poses_3d, np.float64)[..., :2]
    uv = np.asarray(poses_2d, np.float64)
    if xy.shape[-2:] != (NUM_JOINTS, 2) or uv.shape != xy.shape:
        raise ShapeError("poses_3d/poses_2d", ((NUM_JOINTS, 3), (NUM_JOINTS, 2)), (poses_3d.shape, poses_2d.shape))
    xy_mean, uv_mean = xy.mean(axis=-2), uv.mean(axis=-2)
    xc, uc = xy - xy_mean[..., None, :], uv - uv_mean[..., None, :]
    scale = (xc * uc).sum(axis=(-2, -1)) / np.maximum((xc * xc).sum(axis=(-2, -1)), 1e-12)
    return scale, uv_mean - scale[..., None] * xy_mean


def place_on_image(poses_3d: np.ndarray, poses_2d: np.ndarray, scale: np.ndarray, offset: np.ndarray
                   ) -> np.ndarray:
    """Move 3D poses across the image plane onto 2D joints, keeping their depths.

    poses_3d: (..., 14, 3) mm, camera frame, torso-centred; poses_2d:
    (..., 14, 2) px; scale (...,) px per mm and offset (..., 2) px: each
    pose's weak-perspective camera (``weak_perspective_fit``). Each joint's
    x, y become ``(u - offset) / scale``, its z stays, and the result is
    re-centred on its torso centre. Returns (..., 14, 3) mm.
    """
    out = np.array(poses_3d, np.float64, copy=True)
    uv, offset, scale = np.asarray(poses_2d, np.float64), np.asarray(offset), np.asarray(scale)
    out[..., :2] = (uv - offset[..., None, :]) / scale[..., None, None]
    return out - torso_centre(out)[..., None, :]
