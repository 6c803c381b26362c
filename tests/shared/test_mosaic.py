"""Mosaic stage: warps with folded mirroring, coverage, probability maps, index map."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial import Delaunay

from shared.camera import apply_affine
from shared.errors import InvalidInputError
from shared.matching import similarity_affine
from shared.mosaic import (
    SIGMA_PX, compose_mosaic, coverage_mask, coverage_masks, index_map, map_vertices, mirror_affine, probability_maps,
    source_affine, warp_entry,
)
from shared.skeleton import NUM_JOINTS, flip_joints
from shared.sources import mirror_pose


def gradient_image(h: int = 40, w: int = 60) -> np.ndarray:
    ys, xs = np.mgrid[0:h, 0:w]
    return np.stack([xs * 4, ys * 6, (xs + ys) * 2], -1).astype(np.uint8)


def test_mirror_affine_matches_mirror_pose():
    pose = np.random.default_rng(0).uniform(0, 59, (NUM_JOINTS, 2))
    # mirror_pose also swaps the left/right names; flip_joints swaps them back.
    np.testing.assert_allclose(apply_affine(pose, mirror_affine(60)), flip_joints(mirror_pose(pose, 60)))
    np.testing.assert_allclose(apply_affine(pose, mirror_affine(60))[:, 0], 59 - pose[:, 0])


@pytest.mark.parametrize("angle_deg", [0.0, 90.0, 180.0])
def test_warp_of_mirrored_entry_equals_warp_of_flipped_image(angle_deg):
    image = gradient_image()
    flipped = np.ascontiguousarray(image[:, ::-1])
    # Rotations by multiples of 90 degrees with integer shifts sample pixel centres exactly.
    a = np.deg2rad(angle_deg)
    transform = np.array([[np.cos(a), -np.sin(a), 100.0], [np.sin(a), np.cos(a), 70.0]]).round(12)
    direct = warp_entry(flipped, transform, 220)
    folded = warp_entry(image, source_affine(transform, image.shape[1], mirrored=True), 220)
    np.testing.assert_array_equal(direct, folded)
    assert np.array_equal(source_affine(transform, 60, mirrored=False), transform)


def test_coverage_mask_known_answer():
    mask = coverage_mask((40, 60, 3), np.array([[1.0, 0.0, 10.0], [0.0, 1.0, 20.0]]), 220)
    expected = np.zeros((220, 220), bool)
    expected[20:60, 10:70] = True
    np.testing.assert_array_equal(mask, expected)
    # Scaled by 2 about the origin: covers [0, 118] x [0, 78].
    mask = coverage_mask((40, 60, 3), np.array([[2.0, 0.0, 0.0], [0.0, 2.0, 0.0]]), 220)
    assert mask[78, 118] and not mask[80, 120] and mask.sum() == 79 * 119


def test_map_vertices_values_and_occluded_joints():
    rng = np.random.default_rng(1)
    p = rng.uniform(20, 200, (NUM_JOINTS, 2))
    aligned = p + rng.normal(0, 10, p.shape)
    visible = np.ones(NUM_JOINTS, bool)
    visible[5] = False
    vertices, values = map_vertices(p, aligned, visible)
    d2 = np.sum((p - aligned) ** 2, axis=1)
    np.testing.assert_allclose(values[visible], np.exp(-d2[visible] / SIGMA_PX ** 2))
    assert values[5] == 0.0 and np.array_equal(vertices[5], p[5])
    np.testing.assert_array_equal(vertices[visible], aligned[visible])


def test_probability_map_at_vertices_and_centroid():
    # A triangle whose centroid is a pixel centre, plus distant corners.
    tri = np.array([[60.0, 30.0], [30.0, 120.0], [120.0, 90.0]])  # centroid (70, 80)
    values = np.array([0.9, 0.1, 0.5])
    m = probability_maps(tri[None], values[None], 220, step=1)[0]
    for (x, y), v in zip(tri.astype(int), values):
        assert m[y, x] == pytest.approx(v, abs=1e-5)
    assert m[80, 70] == pytest.approx(values.mean(), abs=1e-5)


def test_probability_map_is_barycentric_inside_the_triangles():
    rng = np.random.default_rng(2)
    tri = np.array([[40.0, 40.0], [180.0, 60.0], [90.0, 190.0]])
    values = rng.random(3)
    m = probability_maps(tri[None], values[None], 220, step=1)[0]
    # Known answer from the barycentric coordinates of interior pixel centres.
    for _ in range(50):
        b = rng.dirichlet([2, 2, 2])
        x, y = np.round(b @ tri).astype(int)
        lam = np.linalg.solve(np.vstack([tri.T, np.ones(3)]), [x, y, 1.0])
        if np.all(lam > 0.02):
            assert m[y, x] == pytest.approx(lam @ values, abs=1e-4)


def test_probability_map_outside_the_hull_takes_the_nearest_hull_value():
    tri = np.array([[60.0, 60.0], [160.0, 60.0], [110.0, 150.0]])
    values = np.array([1.0, 0.0, 0.5])
    m = probability_maps(tri[None], values[None], 220, step=1)[0]
    # Straight above the top edge's midpoint (110, 60): the edge's mean value.
    assert m[20, 110] == pytest.approx(0.5, abs=0.02)
    # Beyond a corner: that vertex's value.
    assert m[5, 5] == pytest.approx(1.0, abs=0.02)
    assert m[215, 110] == pytest.approx(0.5, abs=0.02)


def test_probability_map_step_upsampling_stays_close_to_full_resolution():
    rng = np.random.default_rng(3)
    vertices = rng.uniform(10, 210, (2, NUM_JOINTS, 2))
    values = rng.random((2, NUM_JOINTS))
    full = probability_maps(vertices, values, 220, step=1)
    coarse = probability_maps(vertices, values, 220, step=2)
    assert coarse.shape == full.shape == (2, 220, 220) and coarse.dtype == np.float32
    assert np.abs(coarse - full).mean() < 0.02


def test_probability_map_of_collinear_vertices_is_the_nearest_vertex_value():
    points = np.array([[50.0, 100.0], [100.0, 100.0], [150.0, 100.0]])
    m = probability_maps(points[None], np.array([[0.2, 0.6, 1.0]]), 220, step=1)[0]
    assert m[10, 40] == pytest.approx(0.2) and m[180, 100] == pytest.approx(0.6) and m[100, 210] == pytest.approx(1.0)


def test_probability_map_rejects_a_step_that_does_not_divide_the_size():
    with pytest.raises(InvalidInputError):
        probability_maps(np.zeros((1, 3, 2)), np.zeros((1, 3)), 220, step=3)


def test_index_map_prefers_covering_images_and_lowest_index_on_ties():
    maps = np.zeros((3, 2, 3), np.float32)
    maps[0] = [[0.9, 0.2, 0.5], [0.1, 0.1, 0.0]]
    maps[1] = [[0.3, 0.8, 0.5], [0.2, 0.1, 0.0]]
    maps[2] = [[0.1, 0.1, 0.4], [0.9, 0.1, 0.0]]
    covered = np.ones((3, 2, 3), bool)
    covered[2, 1, 0] = False  # map 2 wins (1, 0) on value but does not cover it
    expected = np.array([[0, 1, 0], [1, 0, 0]])
    np.testing.assert_array_equal(index_map(maps, covered), expected)
    # Nobody covers: plain argmax.
    np.testing.assert_array_equal(index_map(maps, np.zeros_like(covered))[1, 0], 2)


def test_compose_mosaic_copies_pixels_by_index():
    rng = np.random.default_rng(4)
    images = rng.integers(0, 255, (4, 5, 6, 3), dtype=np.uint8)
    index = rng.integers(0, 4, (5, 6))
    mosaic = compose_mosaic(images, index)
    for y in range(5):
        for x in range(6):
            np.testing.assert_array_equal(mosaic[y, x], images[index[y, x], y, x])


def test_warp_entry_places_aligned_joints_on_the_query():
    image = gradient_image(80, 60)
    q = np.array([[10.0, 20.0], [40.0, 60.0]])
    p = np.array([[100.0, 50.0], [120.0, 180.0]])
    affine = similarity_affine(q[0], q[1], p[0], p[1])
    warped = warp_entry(image, affine, 220)
    for (qx, qy), (px, py) in zip(q.astype(int), np.round(p).astype(int)):
        np.testing.assert_allclose(warped[py, px].astype(int), image[qy, qx].astype(int), atol=3)


def test_warp_entry_box_equals_the_slice_of_the_whole_warp():
    image = gradient_image(80, 60)
    affine = similarity_affine(np.array([5.0, 7.0]), np.array([50.0, 70.0]), np.array([30.0, 20.0]),
                               np.array([170.0, 200.0]))
    whole = warp_entry(image, affine, 220)
    part = warp_entry(image, affine, 220, box=(13, 40, 150, 97))
    np.testing.assert_array_equal(part, whole[40:97, 13:150])


def test_coverage_masks_stack_the_coverage_mask_of_each_image():
    shapes = [(40, 60, 3), (100, 80, 3)]
    affines = [np.array([[1.0, 0.0, 10.0], [0.0, 1.0, 20.0]]), similarity_affine(
        np.array([5.0, 7.0]), np.array([50.0, 70.0]), np.array([30.0, 20.0]), np.array([170.0, 200.0]))]
    masks = coverage_masks(shapes, affines, 220)
    assert masks.dtype == bool and masks.shape == (2, 220, 220)
    for mask, shape, affine in zip(masks, shapes, affines):
        np.testing.assert_array_equal(mask, coverage_mask(shape, affine, 220))


def numpy_probability_maps(vertices: np.ndarray, values: np.ndarray, size: int, step: int) -> np.ndarray:
    """The maps as numpy computes them (Qhull, cv2 rasterisation, numpy planes
    and fill): the reference the compiled passes must equal bit for bit."""
    points = (vertices - (step - 1) / 2.0) / step
    grid = size // step
    labels = np.zeros((len(values), grid, grid), np.int32)
    planes = [np.zeros((1, 3))]
    for j, (pts, vals) in enumerate(zip(points, values)):
        simplices = Delaunay(pts).simplices
        fixed = np.round(pts * 16).astype(np.int32)
        first = sum(len(p) for p in planes)
        for t, simplex in enumerate(simplices):
            cv2.fillConvexPoly(labels[j], fixed[simplex], first + t, cv2.LINE_8, 4)
        p, v = pts[simplices], vals[simplices]
        e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
        d1, d2 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
        det = e1[:, 0] * e2[:, 1] - e2[:, 0] * e1[:, 1]
        a, b = (d1 * e2[:, 1] - d2 * e1[:, 1]) / det, (e1[:, 0] * d2 - e2[:, 0] * d1) / det
        planes.append(np.column_stack([a, b, v[:, 0] - a * p[:, 0, 0] - b * p[:, 0, 1]]))
    table = np.vstack(planes).astype(np.float32)
    ys, xs = np.mgrid[0:grid, 0:grid].astype(np.float32)
    out = np.take(table[:, 0], labels) * xs + np.take(table[:, 1], labels) * ys + np.take(table[:, 2], labels)
    for j, outside in enumerate(labels == 0):
        _, nearest = cv2.distanceTransformWithLabels(outside.astype(np.uint8), cv2.DIST_L2, 5,
                                                     labelType=cv2.DIST_LABEL_PIXEL)
        out[j][outside] = out[j][~outside][nearest[outside] - 1]
    np.clip(out, min(0.0, values.min()), max(1.0, values.max()), out=out)
    return np.stack([cv2.resize(m, (size, size), interpolation=cv2.INTER_LINEAR) for m in out]) if step > 1 else out


@pytest.mark.parametrize("step", [1, 4])
def test_probability_maps_and_index_map_equal_numpy_bit_for_bit(step):
    """The compiled plane fits, plane evaluation, outside fill and covering
    argmax give numpy's results exactly on fixed random matches: tolerance 0."""
    rng = np.random.default_rng(11)
    vertices = rng.uniform(-20, 240, (6, NUM_JOINTS, 2))
    values = rng.random((6, NUM_JOINTS)) * (rng.random((6, NUM_JOINTS)) > 0.2)
    maps = probability_maps(vertices, values, 220, step)
    np.testing.assert_array_equal(maps, numpy_probability_maps(vertices, values, 220, step))
    covered = rng.random((6, 220, 220)) < 0.7
    covered[:, :40] = False  # a band no image covers: the plain argmax decides
    maps[:, ::7] = maps[0, ::7]  # ties, which the lowest index wins
    score = maps + np.float32(2.0) * covered
    expected = np.argmax(score == score.max(axis=0), axis=0)
    np.testing.assert_array_equal(index_map(maps, covered), expected)
