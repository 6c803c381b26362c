"""Known answers for the 3D errors of ranked hypotheses (shared.pose3d)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from shared.errors import ShapeError
from shared.metrics import procrustes_align
from shared.pose3d import (ALIGNMENTS, GROUPS_3D, SEGMENTS, best_of, error_by_rank, global_rotation, group_means,
                           joint_errors_3d, median_segment_lengths, paired_comparison, pelvis_centred,
                           per_sample_errors, rotation_angles, segment_lengths, summarise_hypotheses)
from shared.skeleton import JOINT_INDEX, NUM_JOINTS, torso_centre


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    """(n, 14, 3) mm, torso-centred, about a person's size."""
    poses = np.random.default_rng(seed).normal(0.0, 300.0, (n, NUM_JOINTS, 3))
    return poses - torso_centre(poses)[:, None]


def test_a_pose_against_itself_is_zero_under_every_alignment():
    gt = random_poses(4)
    for name, errors in joint_errors_3d(gt[:, None], gt).items():
        assert errors.shape == (4, 1, NUM_JOINTS)
        assert np.abs(errors).max() < 1e-6, name


def axis_rotation(axis: str, deg: float) -> np.ndarray:
    """The 3x3 rotation by ``deg`` degrees about the camera's x, y or z axis, written out."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def test_rotation_angles_recover_yaw_pitch_roll_and_the_whole_angle():
    rot = axis_rotation("y", 25.0) @ axis_rotation("x", -10.0) @ axis_rotation("z", 5.0)
    assert np.allclose(rotation_angles(rot)[:3], [25.0, -10.0, 5.0])
    assert np.allclose(rotation_angles(np.stack([axis_rotation("x", 40.0), np.eye(3)])),
                       [[0.0, 40.0, 0.0, 40.0], [0.0, 0.0, 0.0, 0.0]], atol=1e-9)


def test_global_rotation_of_turned_and_of_scaled_copies():
    gt = random_poses(3, seed=4)
    # Turned 30 degrees about the image's vertical axis and moved: nothing is left after the rigid fit.
    turned = gt @ axis_rotation("y", 30.0).T + np.array([50.0, 0.0, -80.0])
    got = global_rotation(turned, gt)
    assert got["mpjpe_rigid"] < 1e-6
    assert np.allclose([got["yaw"], got["pitch"], got["roll"], got["whole"]], [30.0, 0.0, 0.0, 30.0], atol=1e-6)
    # Twice the size about its centroid: no turn, and each joint stays off by its own distance from the centroid.
    centred = gt - gt.mean(axis=1, keepdims=True)
    got = global_rotation(2.0 * centred, centred)
    assert got["whole"] < 1e-6
    assert got["mpjpe_rigid"] == pytest.approx(np.linalg.norm(centred, axis=-1).mean())


def test_a_scaled_rotated_translated_copy_has_zero_pa_but_not_zero_mpjpe():
    gt = random_poses(3, seed=1)
    rot = Rotation.from_euler("xyz", [30, -50, 110], degrees=True).as_matrix()
    copy = 1.7 * gt @ rot.T + np.array([100.0, -40.0, 2000.0])
    errors = joint_errors_3d(copy[:, None], gt)
    assert np.abs(errors["pa_mpjpe"]).max() < 1e-6
    assert errors["mpjpe_pelvis"].mean() > 100 and errors["mpjpe_torso"].mean() > 100


def test_hand_computed_shifts_of_the_whole_pose_and_of_one_hip():
    gt = random_poses(1, seed=2)
    shifted = gt + np.array([10.0, 0.0, 0.0])
    e = joint_errors_3d(shifted[:, None], gt)
    assert np.allclose(e["mpjpe_torso"], 10.0) and np.allclose(e["mpjpe_pelvis"], 0.0, atol=1e-9)
    assert np.allclose(e["pa_mpjpe"], 0.0, atol=1e-6)
    # The right hip 28 mm along x: the pelvis moves 14 mm, so after centring on it every joint is 14 mm off
    # (the hip itself by 28 - 14); as answered, only the hip is off, by 28 mm: a mean of 2 mm over 14 joints.
    moved = gt.copy()
    moved[0, JOINT_INDEX["r_hip"], 0] += 28.0
    e = joint_errors_3d(moved[:, None], gt)
    assert np.allclose(e["mpjpe_pelvis"], 14.0)
    assert np.isclose(e["mpjpe_torso"].mean(), 2.0)


def test_pelvis_centring_puts_the_hips_mean_at_the_origin():
    centred = pelvis_centred(random_poses(2, seed=3) + 500.0)
    hips = centred[:, [JOINT_INDEX["r_hip"], JOINT_INDEX["l_hip"]]].mean(axis=1)
    assert np.abs(hips).max() < 1e-9


def test_pa_matches_a_brute_force_search_over_similarity_transforms():
    gt = random_poses(1, seed=4)[0]
    pred = random_poses(1, seed=5)[0] * 0.8

    def cost(x):  # x: rotation vector (3), log scale, translation (3)
        moved = np.exp(x[3]) * pred @ Rotation.from_rotvec(x[:3]).as_matrix().T + x[4:]
        return ((moved - gt) ** 2).sum()

    best = min((minimize(cost, np.r_[start, 0.0, 0.0, 0.0, 0.0], method="BFGS").fun
                for start in np.random.default_rng(6).normal(0, 1.5, (12, 3))))
    ours = ((procrustes_align(pred, gt) - gt) ** 2).sum()
    assert ours <= best * (1 + 1e-6) and ours >= best * (1 - 1e-3)
    assert np.isclose(joint_errors_3d(pred[None, None], gt[None])["pa_mpjpe"].mean(),
                      np.linalg.norm(procrustes_align(pred, gt) - gt, axis=-1).mean())


def test_best_of_takes_the_smallest_among_the_first_k_and_ties_go_to_the_better_rank():
    per_hyp = np.array([[3.0, 1.0, 0.5], [2.0, 2.0, 9.0], [np.nan, 4.0, 5.0]])
    assert best_of(per_hyp).tolist() == [2, 0, 1]
    assert best_of(per_hyp, 2).tolist() == [1, 0, 1]
    assert best_of(per_hyp, 1).tolist() == [0, 0, 0]
    with pytest.raises(ShapeError):
        best_of(np.zeros((3, 0)))


def test_error_by_rank_and_group_means_hand_computed():
    per_hyp = np.array([[1.0, 2.0, 3.0], [3.0, 4.0, 5.0]])
    assert error_by_rank(per_hyp) == [2.0, 3.0, 4.0]
    assert error_by_rank(per_hyp, 2) == [2.0, 3.0]
    per_joint = np.tile(np.arange(NUM_JOINTS, dtype=float), (2, 1))
    table = group_means(per_joint)
    assert table["all"] == pytest.approx(6.5)
    assert table["feet"] == pytest.approx((JOINT_INDEX["r_ankle"] + JOINT_INDEX["l_ankle"]) / 2)
    assert table["neck"] == JOINT_INDEX["neck"] and table["head"] == JOINT_INDEX["head_top"]
    assert set(table) == {*GROUPS_3D, "all"}


def test_segment_lengths_of_a_hand_built_pose():
    pose = np.zeros((NUM_JOINTS, 3))
    places = {"r_hip": (-130, 0, 0), "l_hip": (130, 0, 0), "r_knee": (-130, 450, 0), "l_knee": (130, 400, 0),
              "r_ankle": (-130, 850, 0), "l_ankle": (130, 800, 0), "r_shoulder": (-180, -500, 0),
              "l_shoulder": (180, -500, 0), "r_elbow": (-180, -220, 0), "l_elbow": (180, -220, 0),
              "r_wrist": (-180, 30, 0), "l_wrist": (180, 30, 0), "neck": (0, -520, 0), "head_top": (0, -760, 0)}
    for name, xyz in places.items():
        pose[JOINT_INDEX[name]] = xyz
    lengths = segment_lengths(pose)
    assert lengths["thigh"].tolist() == [450.0, 400.0] and lengths["hip_width"].tolist() == [260.0]
    assert lengths["forearm"].tolist() == [250.0, 250.0] and lengths["neck_to_head"].tolist() == [240.0]
    med = median_segment_lengths(np.stack([pose, 2 * pose, 3 * pose]))
    assert med["thigh"] == pytest.approx(2 * 425.0)  # the median of 450, 400, 900, 800, 1350, 1200
    assert med["shoulder_width"] == pytest.approx(720.0) and set(med) == set(SEGMENTS)


def test_paired_comparison_hand_computed():
    result = paired_comparison(np.array([1.0, 2.0, 3.0]), np.array([2.0, 2.0, 2.0]))
    assert result["n"] == 3 and result["mean_difference"] == pytest.approx(0.0)
    assert result["standard_error"] == pytest.approx(1.0 / np.sqrt(3.0))
    assert result["share_won"] == pytest.approx(1 / 3)
    assert np.isnan(paired_comparison(np.array([1.0]), np.array([3.0]))["standard_error"])
    with pytest.raises(ShapeError):
        paired_comparison(np.zeros(3), np.zeros(4))


def test_summary_of_hypotheses_with_the_truth_at_rank_three():
    gt = random_poses(5, seed=7)
    far = gt + 100.0 * np.random.default_rng(8).normal(size=gt.shape)
    near = gt + 10.0 * np.random.default_rng(9).normal(size=gt.shape)
    pred = np.stack([far, near, gt, far, far, far], axis=1)  # T = 6
    s = summarise_hypotheses(pred, gt, ks=(2, 5))
    assert s["samples"] == 5 and s["k"] == 6
    for name in ALIGNMENTS:
        table = s[name]
        assert table["best_of_all"]["all"] < 1e-6 and table["best_of_5"]["all"] < 1e-6
        assert 0 < table["best_of_2"]["all"] < table["top1"]["all"]
        assert table["best_rank"] == 3.0 and len(table["by_rank"]) == 5
        assert table["by_rank"][0] == pytest.approx(table["top1"]["all"])
        assert table["by_rank"][2] < 1e-6
    assert s["segments_mm"]["best_of_all"] == pytest.approx(s["segments_mm"]["truth"])
    top1 = per_sample_errors(pred, gt)
    assert set(top1) == set(ALIGNMENTS) and top1["pa_mpjpe"].shape == (5,)
    assert top1["mpjpe_torso"].mean() == pytest.approx(s["mpjpe_torso"]["top1"]["all"])


def test_hypotheses_of_the_wrong_shape_are_refused():
    gt = random_poses(2)
    with pytest.raises(ShapeError):
        joint_errors_3d(gt, gt)
    with pytest.raises(ShapeError):
        joint_errors_3d(gt[:1, None], gt)
