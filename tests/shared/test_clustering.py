import numpy as np
import pytest

from shared import clustering
from shared.errors import InvalidInputError, ShapeError
from shared.skeleton import EVAL_JOINTS


def test_assign_nearest_matches_brute_force_across_chunks():
    rng = np.random.default_rng(0)
    points, centres = rng.normal(size=(1000, 42)), rng.normal(size=(37, 42))
    brute = np.argmin(((points[:, None] - centres[None]) ** 2).sum(-1), axis=1)
    np.testing.assert_array_equal(clustering.assign_nearest(points, centres, chunk=64), brute)


def test_assign_nearest_ties_go_to_the_lowest_index():
    centres = np.array([[1.0, 0.0], [-1.0, 0.0]])
    assert clustering.assign_nearest(np.zeros((1, 2)), centres)[0] == 0


def test_class_means_by_hand_with_an_empty_class():
    values = np.array([[0.0, 2.0], [2.0, 4.0], [10.0, 10.0]])
    means, counts = clustering.class_means(values, np.array([0, 0, 2]), 3)
    np.testing.assert_array_equal(counts, [2, 0, 1])
    np.testing.assert_allclose(means[[0, 2]], [[1.0, 3.0], [10.0, 10.0]])
    assert np.isnan(means[1]).all()


def test_class_means_rejects_out_of_range_labels():
    with pytest.raises(InvalidInputError):
        clustering.class_means(np.zeros((2, 3)), np.array([0, 3]), 3)


def test_build_classes_drops_empty_classes_and_averages_members():
    rng = np.random.default_rng(1)
    poses_3d = np.concatenate([rng.normal(0, 1, (5, 14, 3)), rng.normal(500, 1, (5, 14, 3))])
    poses_2d = np.concatenate([np.full((5, 14, 2), 10.0), np.full((5, 14, 2), 200.0)])
    # The middle centre is far from every pose: no member, dropped.
    centres = np.stack([np.zeros(42), np.full(42, -1e4), np.full(42, 500.0)])
    classes = clustering.build_classes(poses_3d, poses_2d, centres)
    assert classes.num_classes == 2
    np.testing.assert_array_equal(classes.counts, [5, 5])
    np.testing.assert_allclose(classes.means_3d[1], poses_3d[5:].mean(0), rtol=1e-6)
    np.testing.assert_allclose(classes.means_2d[:, 0, 0], [10.0, 200.0])
    np.testing.assert_array_equal(clustering.assign_classes(poses_3d, classes), [0] * 5 + [1] * 5)


def test_flatten_poses_checks_shape():
    assert clustering.flatten_poses(np.zeros((4, 14, 3))).shape == (4, 42)
    with pytest.raises(ShapeError):
        clustering.flatten_poses(np.zeros((4, 13, 3)))


def test_nearest_2d_matches_brute_force_over_visible_evaluated_joints():
    rng = np.random.default_rng(4)
    queries = rng.uniform(0, 220, (300, 14, 2))
    visible = rng.random((300, 14)) < 0.8
    visible[:, 0] = True
    candidates = rng.uniform(0, 220, (37, 14, 2))
    index, error = clustering.nearest_2d(queries, visible, candidates, max_elements=5000)
    for n in range(0, 300, 7):
        scores = []
        for m in range(37):
            d = [np.hypot(*(queries[n, j] - candidates[m, j])) for j in EVAL_JOINTS if visible[n, j]]
            scores.append(sum(d) / len(d))
        assert index[n] == int(np.argmin(scores))
        assert error[n] == pytest.approx(min(scores))


def test_assign_classes_2d_known_answer_and_errors():
    means_2d = np.zeros((2, 14, 2), np.float32)
    means_2d[1] += 10.0
    classes = clustering.PoseClasses(np.zeros((2, 14, 3), np.float32), means_2d, np.ones(2, np.int64))
    query = np.full((1, 14, 2), 8.0)
    visible = np.ones((1, 14), bool)
    labels, error = clustering.assign_classes_2d(query, visible, classes)
    assert labels.tolist() == [1] and error[0] == pytest.approx(np.hypot(2.0, 2.0))
    # An invisible joint does not count, however far off it is.
    query[0, 3] = -1000.0
    visible[0, 3] = False
    assert clustering.assign_classes_2d(query, visible, classes)[1][0] == pytest.approx(np.hypot(2.0, 2.0))
    with pytest.raises(InvalidInputError):
        clustering.assign_classes_2d(query, np.zeros((1, 14), bool), classes)


def test_soft_class_targets_known_answer():
    means_2d = np.zeros((3, 14, 2), np.float32)
    means_2d[1] += 3.0  # every joint 3 px right and down: the fit is 3 * sqrt(2)
    means_2d[2] += 30.0
    classes = clustering.PoseClasses(np.zeros((3, 14, 3), np.float32), means_2d, np.ones(3, np.int64))
    target = clustering.soft_class_targets(np.zeros((14, 2)), np.ones(14, bool), classes, temperature_px=2.0)
    w = np.exp(-np.array([0.0, 3 * np.sqrt(2), 30 * np.sqrt(2)]) / 2.0)
    np.testing.assert_allclose(target, w / w.sum(), rtol=1e-6)
    assert target.dtype == np.float32 and target.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(clustering.fit_2d(np.zeros((1, 14, 2)), np.ones((1, 14), bool), means_2d)[0],
                               [0.0, 3 * np.sqrt(2), 30 * np.sqrt(2)], rtol=1e-6)
    with pytest.raises(InvalidInputError):
        clustering.soft_class_targets(np.zeros((14, 2)), np.ones(14, bool), classes, temperature_px=0.0)


def test_mirror_classes_pairs_a_class_with_its_mirror_image():
    from shared.clustering import mirror_classes
    from shared.skeleton import flip_joints

    rng = np.random.default_rng(5)
    a = rng.normal(0, 300, (14, 3))
    mirror_a = flip_joints(a * np.array([-1.0, 1.0, 1.0]), axis=-2)
    symmetric = (a + mirror_a) / 2  # its own mirror
    means_3d = np.stack([a, symmetric, mirror_a + rng.normal(0, 5, (14, 3))]).astype(np.float32)
    assert mirror_classes(means_3d).tolist() == [2, 1, 0]
