import numpy as np
import pytest

from shared import metrics
from shared.errors import ShapeError
from shared.skeleton import EVAL_JOINTS, JOINT_GROUPS, JOINT_INDEX


def _pose(seed=0, n=None):
    rng = np.random.default_rng(seed)
    shape = (14, 3) if n is None else (n, 14, 3)
    return rng.normal(0, 300, shape)


def _rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))  # a proper rotation


def test_mpjpe_of_a_known_offset_is_the_offset():
    gt = _pose()
    assert metrics.mpjpe(gt + np.array([30.0, 40.0, 0.0]), gt) == pytest.approx(50.0)


def test_mpjpe_ignores_the_neck_by_default_and_batches():
    gt = _pose(n=3)
    pred = gt.copy()
    pred[:, JOINT_INDEX["neck"], 0] += 1000.0  # the neck is not evaluated
    pred[1, JOINT_INDEX["head_top"], 2] += 130.0
    np.testing.assert_allclose(metrics.mpjpe(pred, gt), [0.0, 10.0, 0.0], atol=1e-9)
    assert metrics.mpjpe(pred, gt, joints=range(14))[0] == pytest.approx(1000.0 / 14)


def test_pa_mpjpe_of_rotated_scaled_translated_copy_is_zero():
    gt = _pose(1)
    pred = 1.7 * gt @ _rotation(2).T + np.array([100.0, -50.0, 2000.0])
    assert metrics.pa_mpjpe(pred, gt) == pytest.approx(0.0, abs=1e-8)
    assert metrics.mpjpe(pred, gt) > 100.0


def test_pa_mpjpe_does_not_undo_a_reflection():
    gt = _pose(3)
    mirrored = gt * np.array([-1.0, 1.0, 1.0])
    assert metrics.pa_mpjpe(mirrored, gt) > 1.0


def test_procrustes_matches_scipy_on_a_noisy_copy():
    from scipy.linalg import orthogonal_procrustes

    gt = _pose(4)[list(EVAL_JOINTS)]
    pred = 0.8 * gt @ _rotation(5).T + 20.0 + np.random.default_rng(6).normal(0, 30, gt.shape)
    a, b = pred - pred.mean(0), gt - gt.mean(0)
    rot, sv_sum = orthogonal_procrustes(a, b)  # the optimum here is a proper rotation
    want = sv_sum / np.sum(a ** 2) * a @ rot + gt.mean(0)
    np.testing.assert_allclose(metrics.procrustes_align(pred, gt), want, atol=1e-8)


def test_pose_2d_error_by_hand_with_visibility_mask():
    gt = np.zeros((14, 2))
    pred = np.zeros((14, 2))
    pred[JOINT_INDEX["r_ankle"]] = (3.0, 4.0)     # 5 px, visible
    pred[JOINT_INDEX["l_wrist"]] = (6.0, 8.0)     # 10 px, visible
    pred[JOINT_INDEX["head_top"]] = (100.0, 0.0)  # occluded: not counted
    pred[JOINT_INDEX["neck"]] = (50.0, 0.0)       # visible but not evaluated
    visible = np.ones(14, bool)
    visible[JOINT_INDEX["head_top"]] = False
    err = metrics.pose_2d_error(pred, gt, visible)
    assert np.isnan(err[JOINT_INDEX["head_top"]]) and err[JOINT_INDEX["r_ankle"]] == 5.0
    # 12 visible evaluated joints: 5 + 10 + 10 zeros.
    assert metrics.mean_visible_error(err[None]) == pytest.approx(15.0 / 12)
    groups = metrics.group_errors(err[None])
    assert list(groups) == list(JOINT_GROUPS) + ["all"]
    assert groups["feet"] == pytest.approx(2.5) and groups["hands"] == pytest.approx(5.0)
    assert np.isnan(groups["head"]) and groups["all"] == pytest.approx(15.0 / 12)


def test_side_swap_gain_by_hand():
    r_ankle, l_ankle, r_knee, l_knee = (JOINT_INDEX[n] for n in ("r_ankle", "l_ankle", "r_knee", "l_knee"))
    gt = np.zeros((3, 14, 2))
    gt[:, r_ankle], gt[:, l_ankle] = (0.0, 0.0), (30.0, 40.0)  # the ankles 50 px apart
    pred = gt.copy()
    pred[0, [r_ankle, l_ankle]] = gt[0, [l_ankle, r_ankle]]  # sample 0 answers the ankles swapped
    pred[1, r_ankle] = (3.0, 4.0)  # sample 1: right, 5 px off
    visible = np.ones((3, 14), bool)
    visible[2, l_knee] = visible[2, l_ankle] = False  # sample 2: no left leg joint to swap with
    pred[2, r_ankle] = (30.0, 40.0)
    gain = metrics.side_swap_gain(pred, gt, visible, "legs")
    # Sample 0 over the 6 leg joints: as given, both ankles 50 px off; swapped, none: (100 - 0) / 6.
    # Sample 1: as given 5 px; swapped, r_ankle is |(3, 4) - (30, 40)| = 45 px and l_ankle 50: (5 - 95) / 6.
    np.testing.assert_allclose(gain, [100 / 6, (5 - 95) / 6, 0.0])
    # Its brute-force reference: the visible pairs only, by loops.
    rng = np.random.default_rng(0)
    pred, gt = rng.normal(0, 30, (20, 14, 2)), rng.normal(0, 30, (20, 14, 2))
    visible = rng.random((20, 14)) < 0.7
    legs = [JOINT_INDEX[n] for n in ("r_ankle", "r_knee", "r_hip", "l_hip", "l_knee", "l_ankle")]
    other = {j: legs[5 - k] for k, j in enumerate(legs)}
    for n, got in enumerate(metrics.side_swap_gain(pred, gt, visible, "legs")):
        pairs = [j for j in legs if visible[n, j] and visible[n, other[j]]]
        want = (np.mean([np.linalg.norm(pred[n, j] - gt[n, j]) - np.linalg.norm(pred[n, j] - gt[n, other[j]])
                         for j in pairs]) if pairs else 0.0)
        assert got == pytest.approx(want)


def test_sides_oracle_error_sets_each_group_right_by_the_annotation():
    r_ankle, l_ankle, r_wrist, l_wrist = (JOINT_INDEX[n] for n in ("r_ankle", "l_ankle", "r_wrist", "l_wrist"))
    gt = np.zeros((2, 14, 2))
    gt[:, r_ankle], gt[:, l_ankle] = (0.0, 0.0), (30.0, 40.0)
    gt[:, r_wrist], gt[:, l_wrist] = (0.0, 100.0), (60.0, 180.0)
    pred = gt.copy()
    pred[0, [r_ankle, l_ankle]] = gt[0, [l_ankle, r_ankle]]  # sample 0: legs swapped, arms right
    pred[0, [r_wrist, l_wrist]] += 3.0                        # ... and the wrists off by (3, 3)
    pred[1, [r_wrist, l_wrist]] = gt[1, [l_wrist, r_wrist]]  # sample 1: arms swapped
    pred[1, r_ankle] = (3.0, 4.0)                             # ... and the right ankle 5 px off
    visible = np.ones((2, 14), bool)
    err = metrics.sides_oracle_error(pred, gt, visible)
    want = np.zeros((2, 14))
    want[0, [r_wrist, l_wrist]] = np.hypot(3.0, 3.0)  # the swap would put them 100 px off: kept
    want[1, r_ankle] = 5.0                            # swapping the legs would cost 90 px: kept
    np.testing.assert_allclose(err, want, atol=1e-9)
    # Never worse than the answer as given, on the pairs that decide it.
    rng = np.random.default_rng(1)
    pred, gt = rng.normal(0, 30, (50, 14, 2)), rng.normal(0, 30, (50, 14, 2))
    both = np.ones((50, 14), bool)
    assert np.nansum(metrics.sides_oracle_error(pred, gt, both)) <= np.nansum(metrics.pose_2d_error(pred, gt, both))


def test_error_profile_by_hand():
    errors = np.full((2, 14), np.nan)
    errors[0, :5] = [1.0, 2.0, 3.0, 50.0, 44.0]
    errors[1, 0] = 100.0
    errors[1, JOINT_INDEX["neck"]] = 500.0  # not evaluated
    profile = metrics.error_profile(errors)
    # Six visible evaluated pairs: 1, 2, 3, 44, 50, 100; three over 40 px, with 194 of the 200 px.
    assert profile["median"] == pytest.approx(23.5)
    assert profile["p90"] == pytest.approx(75.0)  # numpy's linear rule: 50 + 0.5 * (100 - 50)
    assert profile["gross_share"] == pytest.approx(3 / 6)
    assert profile["gross_error_share"] == pytest.approx(194 / 200)
    assert np.isnan(metrics.error_profile(np.full((1, 14), np.nan))["median"])


def test_best_of_k_picks_the_smallest_in_the_first_k():
    per_hyp = np.array([[3.0, 1.0, 0.5], [np.nan, 2.0, 9.0], [1.0, 2.0, 0.1]])
    np.testing.assert_array_equal(metrics.best_of_k(per_hyp), [2, 1, 2])
    np.testing.assert_array_equal(metrics.best_of_k(per_hyp, k=2), [1, 1, 0])


def test_shape_errors_name_the_argument():
    with pytest.raises(ShapeError, match="gt"):
        metrics.mpjpe(np.zeros((13, 3)), np.zeros((13, 3)))
    with pytest.raises(ShapeError, match="visible"):
        metrics.pose_2d_error(np.zeros((14, 2)), np.zeros((14, 2)), np.ones(13, bool))
