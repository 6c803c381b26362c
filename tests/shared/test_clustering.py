import numpy as np
import pytest

from shared import clustering
from shared.errors import InvalidInputError, ShapeError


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
