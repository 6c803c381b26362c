import numpy as np
import pytest

from shared import camera as cam
from shared.errors import InvalidInputError, ShapeError
from shared.skeleton import TORSO_JOINTS, torso_centre


def _pose(seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(14, 3)) * 300 + [100, -50, 900]


def test_rotation_is_proper_and_known_at_zero():
    r = cam.rotation_world_to_camera(0.0, 0.0)
    # World up (+z) is camera up (-y); world +y is the viewing direction (+z).
    assert np.allclose(r @ [0, 0, 1], [0, -1, 0])
    assert np.allclose(r @ [0, 1, 0], [0, 0, 1])
    for a, e in [(37.0, -20.0), (200.0, 45.0)]:
        r = cam.rotation_world_to_camera(a, e)
        assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)


def test_elevation_looks_down():
    # A camera above the person (e > 0) sees the head higher in the image than at e = 0,
    # and the optical axis points down: world down (-z) has a positive camera z part.
    r = cam.rotation_world_to_camera(0.0, 30.0)
    assert (r @ [0, 0, -1])[2] == pytest.approx(np.sin(np.deg2rad(30)))


def test_project_points_known_answer():
    c = cam.Camera(0, 0, distance_mm=1000.0, focal_px=500.0, cx=110.0, cy=100.0)
    uv = cam.project_points(np.array([[100.0, -200.0, 0.0], [0.0, 0.0, 1000.0]]), c)
    assert np.allclose(uv, [[160.0, 0.0], [110.0, 100.0]])


def test_view_pose_round_trip_and_box():
    pose_3d, pose_2d, c = cam.view_pose(_pose(), 123.0, -30.0, 6000.0)
    assert pose_3d.shape == (14, 3) and pose_2d.shape == (14, 2)
    assert np.allclose(torso_centre(pose_3d), 0.0, atol=1e-9)
    assert np.abs(cam.project_points(pose_3d, cam.Camera.from_dict(c.to_dict())) - pose_2d).max() < 1e-9
    # The normalisation box: the joints' bounding box is centred, its longer side is 220 / 1.4.
    lo, hi = pose_2d.min(0), pose_2d.max(0)
    assert np.allclose((lo + hi) / 2, 110.0)
    assert np.max(hi - lo) == pytest.approx(220 / 1.4)


def test_view_pose_preserves_lengths():
    pose = _pose(3)
    pose_3d, _, _ = cam.view_pose(pose, 10.0, 44.0, 5000.0)
    d0 = np.linalg.norm(pose[:, None] - pose[None], axis=-1)
    d1 = np.linalg.norm(pose_3d[:, None] - pose_3d[None], axis=-1)
    assert np.allclose(d0, d1)


def test_sample_views_ranges():
    az, el, dist = cam.sample_views(np.random.default_rng(0), 5000)
    assert az.min() >= 0 and az.max() < 360 and el.min() >= -45 and el.max() <= 45
    assert dist.min() >= cam.DISTANCE_RANGE_MM[0] and dist.max() <= cam.DISTANCE_RANGE_MM[1]


def test_normalisation_box_uses_visible_joints_only():
    p = np.zeros((14, 2))
    p[:, 0] = np.arange(14) * 10.0
    vis = np.zeros(14, bool)
    vis[[2, 4]] = True
    assert cam.normalisation_box(p, vis) == pytest.approx((30.0, 0.0, 28.0))


def test_crop_to_box_maps_points_like_the_affine():
    image = np.zeros((300, 400, 3), np.uint8)
    image[150, 200] = 255
    crop = cam.crop_to_box(image, 200.0, 150.0, 220.0)
    assert crop.shape == (220, 220, 3) and crop[110, 110].max() == 255
    a = cam.box_to_crop_affine(200.0, 150.0, 220.0)
    assert np.allclose(cam.apply_affine(np.array([200.0, 150.0]), a), [110, 110])


def test_bad_input():
    with pytest.raises(ShapeError):
        cam.view_pose(np.zeros((13, 3)), 0, 0, 5000)
    bad = _pose()
    bad[3, 1] = np.nan
    with pytest.raises(InvalidInputError):
        cam.view_pose(bad, 0, 0, 5000)
    with pytest.raises(InvalidInputError):
        cam.normalisation_box(np.ones((14, 2)))


def test_roll_view_quarter_turn_known_answer():
    # A vertical stick in front of the camera: a quarter roll lays it flat.
    pose_3d = np.zeros((14, 3))
    pose_3d[:, 1] = np.linspace(-700.0, 700.0, 14)  # y down, mm
    raw = cam.Camera(0, 0, 5000.0, cam.RAW_FOCAL_PX, 0.0, 0.0)
    p2 = cam.project_points(pose_3d, raw)
    p2 = cam.apply_affine(p2, cam.box_to_crop_affine(*cam.normalisation_box(p2)))
    r2, r3, _ = cam.roll_view(p2, pose_3d, 90.0)
    # x' = -y, y' = x for a +90 degree turn of (x, y).
    np.testing.assert_allclose(r3[:, 0], -pose_3d[:, 1], atol=1e-9)
    np.testing.assert_allclose(r3[:, 1], 0.0, atol=1e-9)
    # In the new box the stick is horizontal, through the centre, spanning 1 / 1.4 of the box.
    np.testing.assert_allclose(r2[:, 1], 110.0, atol=1e-9)
    np.testing.assert_allclose(np.ptp(r2[:, 0]), 220.0 / cam.BOX_SCALE, atol=1e-9)
    assert r2[0, 0] > r2[-1, 0]  # the top end (y = -700) now lies to the right


def test_roll_view_is_a_camera_roll_and_undoes():
    p3, p2, _ = cam.view_pose(_pose(3), 40.0, 15.0, 6000.0)
    r2, r3, affine = cam.roll_view(p2, p3, 37.0)
    # The rolled 3D pose, projected and normalised afresh, gives the rolled 2D pose.
    raw = cam.project_points(r3, cam.Camera(0, 0, 6000.0, cam.RAW_FOCAL_PX, 0.0, 0.0))
    np.testing.assert_allclose(cam.apply_affine(raw, cam.box_to_crop_affine(*cam.normalisation_box(raw))), r2,
                               atol=1e-9)
    np.testing.assert_allclose(cam.apply_affine(p2, affine), r2, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(r3, axis=1), np.linalg.norm(p3, axis=1), atol=1e-9)
    b2, b3, _ = cam.roll_view(r2, r3, -37.0)
    np.testing.assert_allclose(b2, p2, atol=1e-9)
    np.testing.assert_allclose(b3, p3, atol=1e-9)
    with pytest.raises(ShapeError):
        cam.roll_view(p2[:5], p3, 10.0)


def _pose_3d(seed=0):
    pose = np.random.default_rng(seed).normal(0, 300, (14, 3))
    return pose - pose[list(TORSO_JOINTS)].mean(axis=0)


def test_weak_perspective_fit_recovers_an_exact_scaled_orthographic_camera():
    from shared.camera import weak_perspective_fit

    poses = np.stack([_pose_3d(0), _pose_3d(1)])
    uv = poses[..., :2] * np.array([0.05, 0.02])[:, None, None] + np.array([[110.0, 90.0], [20.0, -5.0]])[:, None]
    scale, offset = weak_perspective_fit(poses, uv)
    np.testing.assert_allclose(scale, [0.05, 0.02])
    np.testing.assert_allclose(offset, [[110.0, 90.0], [20.0, -5.0]])
    with pytest.raises(ShapeError):
        weak_perspective_fit(poses, uv[:, :13])


def test_place_on_image_moves_joints_across_the_image_plane_and_keeps_depths():
    from shared.camera import place_on_image

    pose = _pose_3d(2)
    uv = pose[:, :2] * 0.04 + 110.0
    np.testing.assert_allclose(place_on_image(pose, uv, 0.04, np.array([110.0, 110.0])), pose, atol=1e-9)
    moved = uv.copy()
    moved[0] += [4.0, -2.0]  # the right ankle (not a torso joint) 4 px right and 2 px up
    out = place_on_image(pose, moved, 0.04, np.array([110.0, 110.0]))
    want = pose.copy()
    want[0, :2] += [100.0, -50.0]  # px / (0.04 px per mm)
    np.testing.assert_allclose(out, want, atol=1e-9)
    np.testing.assert_allclose(out[list(TORSO_JOINTS)].mean(axis=0), 0.0, atol=1e-9)


def test_zoom_affine_zooms_about_the_centre_pixel_then_shifts():
    a = cam.zoom_affine(221, 101, 0.5, 3.0, -2.0)
    # The centre pixel (110, 50) stays, then moves by the shift; a corner moves half way to the centre.
    np.testing.assert_allclose(cam.apply_affine(np.array([[110.0, 50.0], [0.0, 0.0], [220.0, 100.0]]), a),
                               [[113.0, 48.0], [58.0, 23.0], [168.0, 73.0]])
    np.testing.assert_allclose(cam.zoom_affine(220, 220, 1.0), [[1, 0, 0], [0, 1, 0]])
