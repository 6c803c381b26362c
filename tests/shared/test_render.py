import numpy as np

from shared import render


def test_draw_skeleton_marks_joints_and_keeps_input():
    image = np.zeros((100, 100, 3), np.uint8)
    pose = np.stack([np.linspace(10, 90, 14), np.full(14, 50.0)], axis=1)
    out = render.draw_skeleton(image, pose)
    assert out.shape == image.shape and image.max() == 0
    assert out[50, 10].max() > 0 and out[5, 5].max() == 0


def test_draw_pose_3d_and_sheet_shapes():
    pose = np.random.default_rng(0).normal(size=(14, 3)) * 300
    view = render.draw_pose_3d(pose, size=120, azimuth_deg=90, label="side")
    assert view.shape == (120, 120, 3) and view.dtype == np.uint8
    sheet = render.contact_sheet([np.zeros((20, 30, 3), np.uint8)] * 5, [np.full((14, 2), 5.0)] * 5, columns=2)
    assert sheet.shape == (3 * 22 + 2, 2 * 32 + 2, 3)
