import numpy as np
import pytest

from services.train.classes import fit_pose_classes, load_classes, save_classes
from shared.clustering import assign_classes
from shared.errors import DataSourceError, InvalidInputError


def _blobs(k=6, per=40, seed=0):
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-800, 800, (k, 14, 3))
    truth = np.repeat(np.arange(k), per)
    poses_3d = centres[truth] + rng.normal(0, 10, (k * per, 14, 3))
    poses_2d = np.repeat(np.arange(k, dtype=float), per)[:, None, None] * np.ones((1, 14, 2))
    return poses_3d, poses_2d, truth, centres


def test_kmeans_recovers_separable_clusters():
    poses_3d, poses_2d, truth, centres = _blobs()
    classes = fit_pose_classes(poses_3d, poses_2d, 6, seed=0, batch_size=64)
    assert classes.num_classes == 6 and classes.counts.sum() == len(truth)
    labels = assign_classes(poses_3d, classes)
    # Same partition up to the naming of the classes.
    mapping = {t: labels[truth == t][0] for t in range(6)}
    assert len(set(mapping.values())) == 6
    np.testing.assert_array_equal(labels, [mapping[t] for t in truth])
    for t in range(6):
        c = mapping[t]
        np.testing.assert_allclose(classes.means_3d[c], poses_3d[truth == t].mean(0), atol=1e-3)
        np.testing.assert_allclose(classes.means_2d[c], t)  # the members' own 2D mean
        assert np.abs(classes.means_3d[c] - centres[t]).max() < 15.0


def test_too_many_classes_for_too_few_distinct_poses_are_dropped():
    _, poses_2d, truth, centres = _blobs(k=3, per=5)
    poses_3d = centres[truth]  # 15 poses but only 3 distinct ones: 5 of 8 classes stay empty
    classes = fit_pose_classes(poses_3d, poses_2d, 8, seed=0, batch_size=16)
    assert classes.num_classes == 3
    np.testing.assert_array_equal(classes.counts, [5, 5, 5])


def test_k_larger_than_the_number_of_poses_is_a_clear_error():
    poses_3d, poses_2d, _, _ = _blobs(k=2, per=3)
    with pytest.raises(InvalidInputError, match="K = 7 pose classes but only 6 training poses"):
        fit_pose_classes(poses_3d, poses_2d, 7)


def test_save_and_load_round_trip(tmp_path):
    poses_3d, poses_2d, _, _ = _blobs(k=3, per=10)
    classes = fit_pose_classes(poses_3d, poses_2d, 3, batch_size=16)
    save_classes(tmp_path / "c.npz", classes)
    back = load_classes(tmp_path / "c.npz")
    np.testing.assert_array_equal(back.means_3d, classes.means_3d)
    np.testing.assert_array_equal(back.counts, classes.counts)
    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(DataSourceError):
        load_classes(tmp_path / "bad.npz")
