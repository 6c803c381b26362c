"""Pose-aware blending: window law, integral-image histograms vs a per-pixel reference."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from shared.blending import (
    R_MAX_PX, R_MIN_PX, R_SLOPE, blend_images, blend_images_reference, blend_weights, skeleton_distance, window_counts,
    window_radius, window_support, window_supports,
)
from shared.skeleton import LIMBS


def brute_force_weights(index: np.ndarray, radius: np.ndarray, n: int) -> np.ndarray:
    """Per-pixel loops: the normalised histogram of index over the clipped window."""
    h, w = index.shape
    out = np.zeros((n, h, w))
    for v in range(h):
        for u in range(w):
            r = radius[v, u]
            window = index[max(v - r, 0):v + r + 1, max(u - r, 0):u + r + 1]
            out[:, v, u] = np.bincount(window.ravel(), minlength=n) / window.size
    return out


def test_window_radius_law_known_values():
    distance = np.array([0.0, 1.0, 10.0, 1000.0])
    expected = np.clip(np.rint(R_MIN_PX + R_SLOPE * distance), R_MIN_PX, R_MAX_PX)
    np.testing.assert_array_equal(window_radius(distance), expected)
    assert window_radius(np.array([0.0]))[0] == R_MIN_PX and window_radius(np.array([1e6]))[0] == R_MAX_PX
    np.testing.assert_array_equal(window_radius(np.array([0.0, 5.0, 50.0]), r_min=1, slope=0.5, r_max=10),
                                  [1, 4, 10])


def test_skeleton_distance_is_zero_on_the_limbs_and_grows_away():
    pose = np.array([[50, 200], [55, 160], [60, 120], [100, 120], [105, 160], [110, 200],
                     [30, 120], [35, 90], [60, 60], [100, 60], [125, 90], [130, 120],
                     [80, 55], [80, 25]], np.float64)
    d = skeleton_distance(pose, 220)
    assert d.shape == (220, 220) and d.dtype == np.float32
    for a, b in LIMBS:
        mid = np.round((pose[a] + pose[b]) / 2).astype(int)
        assert d[mid[1], mid[0]] <= 1.0
    # Away from the limbs: the point-to-segment distance, up to line rasterisation.
    for u, v in [(200, 25), (5, 5), (80, 110), (190, 210)]:
        x = np.array([u, v], float)
        exact = min(np.linalg.norm(x - (pose[a] + np.clip((x - pose[a]) @ (pose[b] - pose[a])
                                                           / np.sum((pose[b] - pose[a]) ** 2), 0, 1)
                                        * (pose[b] - pose[a]))) for a, b in LIMBS)
        assert d[v, u] == pytest.approx(exact, abs=1.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_integral_image_weights_equal_the_per_pixel_reference(seed):
    rng = np.random.default_rng(seed)
    h, w, n = 11, 9, 4
    index = rng.integers(0, n, (h, w))
    radius = rng.integers(0, 6, (h, w)).astype(np.int32)
    weights = blend_weights(index, radius, n)
    np.testing.assert_allclose(weights, brute_force_weights(index, radius, n), atol=1e-6)
    counts, area = window_counts(index, radius, np.array([2, 0]))
    reference = brute_force_weights(index, radius, n).reshape(n, -1).T * area[:, None]
    np.testing.assert_allclose(counts, reference[:, [2, 0]], atol=1e-9)


def test_weights_sum_to_one_per_pixel():
    rng = np.random.default_rng(3)
    index = rng.integers(0, 14, (40, 50))
    radius = window_radius(rng.uniform(0, 60, (40, 50)))
    weights = blend_weights(index, radius, 14)
    assert weights.shape == (14, 40, 50)
    np.testing.assert_allclose(weights.sum(axis=0), 1.0, atol=1e-5)
    # Radius 0 gives one-hot weights: the index itself.
    onehot = blend_weights(index, np.zeros_like(radius), 14)
    np.testing.assert_array_equal(onehot.argmax(axis=0), index)
    assert np.all(onehot.max(axis=0) == 1.0)


def test_blending_constant_images_returns_the_constant():
    rng = np.random.default_rng(4)
    images = np.full((14, 30, 40, 3), (17, 128, 250), np.uint8)
    index = rng.integers(0, 14, (30, 40))
    out = blend_images(images, index, window_radius(rng.uniform(0, 40, (30, 40))))
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out, images[0])


def test_blend_images_equals_the_per_pixel_weighted_sum():
    rng = np.random.default_rng(5)
    h, w, n = 12, 10, 5
    images = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    index = rng.integers(0, n - 1, (h, w))  # image n - 1 is never used
    radius = rng.integers(0, 4, (h, w)).astype(np.int32)
    weights = brute_force_weights(index, radius, n)
    expected = np.rint(np.einsum("jhw,jhwc->hwc", weights, images.astype(float)))
    np.testing.assert_allclose(blend_images(images, index, radius), expected, atol=1)


def test_window_support_covers_every_pixel_whose_window_meets_the_mask():
    rng = np.random.default_rng(6)
    index = np.zeros((30, 40), np.int64)
    index[10:14, 20:23] = 1
    radius = rng.integers(0, 5, (30, 40)).astype(np.int32)
    x0, y0, x1, y1 = window_support(index == 1, int(radius.max()))
    weights = blend_weights(index, radius, 2)[1]
    outside = np.ones_like(weights, bool)
    outside[y0:y1, x0:x1] = False
    assert weights[~outside].max() > 0 and np.all(weights[outside] == 0)
    assert (x0, y0, x1, y1) == (20 - 4, 10 - 4, 23 + 4, 14 + 4)
    assert window_support(index == 5, 3) is None
    assert window_support(np.ones((5, 6), bool), 10) == (0, 0, 6, 5)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_blend_images_equals_the_reference_bit_for_bit(seed):
    """The compiled pass (own integral images, one-label windows copied) gives
    exactly the numpy reference on fixed random inputs: tolerance 0."""
    rng = np.random.default_rng(seed)
    h, w, n = 60, 70, 6
    images = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    # Blobs of labels, as an index map has, plus a label that never occurs.
    index = (cv2.resize(rng.integers(0, n - 1, (6, 7)).astype(np.uint8), (w, h),
                        interpolation=cv2.INTER_NEAREST)).astype(np.int64)
    radius = window_radius(rng.uniform(0, 40, (h, w)))
    np.testing.assert_array_equal(blend_images(images, index, radius), blend_images_reference(images, index, radius))


def test_window_supports_equal_window_support_of_each_label():
    rng = np.random.default_rng(8)
    index = cv2.resize(rng.integers(0, 5, (5, 6)).astype(np.uint8), (40, 30), interpolation=cv2.INTER_NEAREST)
    supports = window_supports(index.astype(np.int64), 7, 3)
    assert supports == [window_support(index == j, 3) for j in range(7)]
    assert supports[5] is None and supports[6] is None
