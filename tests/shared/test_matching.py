"""Eq. 1-3 matching: alignment, weights, costs, and exact search vs brute force."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.camera import apply_affine
from shared.errors import EmptyPoolError, InvalidInputError, ShapeError
from shared.matching import (
    OCCLUSION_PENALTY_PX, build_index, farthest_neighbour, joint_costs, joint_weights, search,
    search_brute_force, similarity_affine,
)
from shared.skeleton import JOINT_INDEX, NEIGHBOURS, NUM_JOINTS
from shared.sources import Pool

# A standing person in a 220 frame (LSP order), ~150 px tall.
STANDING = np.array([
    [95, 190], [97, 150], [100, 110], [120, 110], [123, 150], [125, 190],
    [80, 110], [85, 85], [95, 60], [125, 60], [135, 85], [140, 110],
    [110, 55], [110, 30],
], np.float64)


def make_pool(n: int, seed: int, occlusion: float = 0.15, jitter: float = 25.0) -> Pool:
    """n entries: the standing pose under a random similarity, jittered, with random occlusions."""
    rng = np.random.default_rng(seed)
    angle = rng.uniform(-np.pi, np.pi, n)
    scale = rng.uniform(0.4, 1.6, n)
    rot = scale[:, None, None] * np.stack([np.stack([np.cos(angle), -np.sin(angle)], -1),
                                           np.stack([np.sin(angle), np.cos(angle)], -1)], -2)
    poses = np.einsum("nab,kb->nka", rot, STANDING - 110) + rng.uniform(50, 250, (n, 1, 2))
    poses += rng.normal(0, jitter, poses.shape)
    visible = rng.random((n, NUM_JOINTS)) > occlusion
    return Pool(poses.astype(np.float32), visible, np.zeros(n, np.int64), np.zeros(n, bool), [],
                [f"e{k}" for k in range(n)])


def make_query(seed: int) -> np.ndarray:
    return STANDING + np.random.default_rng(seed + 1000).normal(0, 12, STANDING.shape)


def test_similarity_affine_maps_both_points_exactly():
    rng = np.random.default_rng(0)
    for _ in range(20):
        sa, sb, da, db = rng.uniform(-300, 300, (4, 2))
        affine = similarity_affine(sa, sb, da, db)
        np.testing.assert_allclose(apply_affine(np.stack([sa, sb]), affine), np.stack([da, db]), atol=1e-9)
        # A similarity: equal column norms, orthogonal columns, no reflection.
        lin = affine[:, :2]
        assert np.isclose(np.linalg.norm(lin[:, 0]), np.linalg.norm(lin[:, 1]))
        assert abs(lin[:, 0] @ lin[:, 1]) < 1e-9 and np.linalg.det(lin) > 0


def test_search_transforms_map_q_j_and_q_i_onto_p_j_and_p_i():
    pool = make_pool(200, seed=1)
    p = make_query(1)
    matches, transforms, _ = search(build_index(pool), p)
    for j in range(NUM_JOINTS):
        i = farthest_neighbour(p, j)
        q = pool.poses[matches[j]].astype(np.float64)
        np.testing.assert_allclose(apply_affine(q[[j, i]], transforms[j]), p[[j, i]], atol=1e-6)


def test_joint_weights_sum_to_one_and_skip_j_and_occluded():
    pose = make_query(2)
    visible = np.ones(NUM_JOINTS, bool)
    visible[[3, 9]] = False
    for j in range(NUM_JOINTS):
        for vis in (None, visible):
            w = joint_weights(pose, vis, j)
            assert w[j] == 0.0 and np.isclose(w.sum(), 1.0) and np.all(w >= 0)
        w = joint_weights(pose, visible, j)
        assert np.all(w[[3, 9]] == 0.0)


def test_joint_weights_known_answer():
    # Joints 1 and 2 at distances 10 and 30 from joint 0, all others at 60.
    pose = np.zeros((NUM_JOINTS, 2))
    pose[1:, 0] = 60.0
    pose[1, 0], pose[2, 0] = 10.0, 30.0
    w = joint_weights(pose, None, 0)
    inverse = np.array([0, 1 / 10, 1 / 30] + [1 / 60] * 11)
    np.testing.assert_allclose(w, inverse / inverse.sum())


def test_farthest_neighbour_picks_farthest_and_lowest_on_ties():
    pose = STANDING.copy()
    neck = JOINT_INDEX["neck"]
    # neck's neighbours: shoulders 8, 9 and head 13.
    assert NEIGHBOURS[neck] == (8, 9, 13)
    pose[13] = pose[neck] + [0, -200]
    assert farthest_neighbour(pose, neck) == 13
    pose[8], pose[9], pose[13] = pose[neck] + [-30, 0], pose[neck] + [30, 0], pose[neck] + [0, -30]
    assert farthest_neighbour(pose, neck) == 8


def test_cost_of_a_pose_with_itself_and_its_similar_copies_is_zero():
    p = make_query(3)
    visible = np.ones((1, NUM_JOINTS), bool)
    for j in range(NUM_JOINTS):
        assert joint_costs(p, p[None], visible, j)[0] == pytest.approx(0.0, abs=1e-9)
    # Eq. 2 aligns q by a similarity first: a rotated, scaled, shifted copy costs 0 too.
    moved = apply_affine(p, similarity_affine(p[0], p[1], [400.0, -20.0], [330.0, 80.0]))
    for j in range(NUM_JOINTS):
        assert joint_costs(p, moved[None], visible, j)[0] == pytest.approx(0.0, abs=1e-9)


def test_cost_known_answer_for_one_displaced_joint():
    p = STANDING.copy()
    j, k, delta = JOINT_INDEX["r_knee"], JOINT_INDEX["l_wrist"], np.array([6.0, 8.0])  # |delta| = 10
    q = p.copy()
    q[k] += delta  # k is neither j nor its aligning neighbour, so q' = q
    others = np.arange(NUM_JOINTS) != j
    inverse_p = np.where(others, 1.0 / np.maximum(np.linalg.norm(p - p[j], axis=1), 1e-9), 0.0)
    inverse_q = np.where(others, 1.0 / np.maximum(np.linalg.norm(q - q[j], axis=1), 1e-9), 0.0)
    expected = (inverse_p[k] / inverse_p.sum() + inverse_q[k] / inverse_q.sum()) * 10.0
    cost = joint_costs(p, q[None], np.ones((1, NUM_JOINTS), bool), j)[0]
    assert cost == pytest.approx(expected, rel=1e-12)


def test_occluded_joint_costs_the_penalty_and_leaves_the_weights():
    p = STANDING.copy()
    j, k = JOINT_INDEX["r_hip"], JOINT_INDEX["head_top"]
    visible = np.ones((1, NUM_JOINTS), bool)
    visible[0, k] = False
    q = p.copy()
    q[k] = [np.nan, np.nan]  # an occluded joint's coordinates are never read
    cost = joint_costs(p, q[None], visible, j)[0]
    assert cost == pytest.approx(joint_weights(p, None, j)[k] * OCCLUSION_PENALTY_PX, rel=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_search_equals_brute_force_with_occlusions(seed):
    pool = make_pool(120, seed=seed, occlusion=0.25)
    index = build_index(pool)
    for query_seed in range(3):
        p = make_query(10 * seed + query_seed)
        fast = search(index, p)
        slow = search_brute_force(pool, p)
        for a, b in zip(fast, slow):
            np.testing.assert_array_equal(a, b)


def test_search_is_exact_on_near_ties_and_breaks_ties_by_lowest_index():
    # Entries closer than float32 can tell apart, and exact duplicates.
    base = make_pool(30, seed=7, occlusion=0.1)
    rng = np.random.default_rng(7)
    near = base.poses.astype(np.float64)[np.repeat(np.arange(30), 4)] + rng.normal(0, 1e-4, (120, NUM_JOINTS, 2))
    poses = np.concatenate([near, near[:20]]).astype(np.float32)
    visible = np.concatenate([np.repeat(base.visible, 4, axis=0), np.repeat(base.visible, 4, axis=0)[:20]])
    pool = Pool(poses, visible, np.zeros(len(poses), np.int64), np.zeros(len(poses), bool), [],
                [f"e{k}" for k in range(len(poses))])
    index = build_index(pool)
    for query_seed in range(4):
        p = make_query(query_seed)
        matches, _, costs = search(index, p)
        slow_matches, _, slow_costs = search_brute_force(pool, p)
        np.testing.assert_array_equal(matches, slow_matches)
        np.testing.assert_array_equal(costs, slow_costs)
        assert np.all(matches < 120)  # the duplicates at 120.. tie with earlier entries


def test_search_never_returns_an_entry_occluded_at_j_or_i():
    pool = make_pool(150, seed=5, occlusion=0.4)
    index = build_index(pool)
    for s in range(5):
        p = make_query(s)
        matches, _, _ = search(index, p)
        for j, m in enumerate(matches):
            assert pool.visible[m, j] and pool.visible[m, farthest_neighbour(p, j)]


def test_bad_input_raises_domain_errors():
    pool = make_pool(20, seed=0)
    index = build_index(pool)
    with pytest.raises(EmptyPoolError):
        build_index(Pool(np.zeros((0, 14, 2), np.float32), np.zeros((0, 14), bool), np.zeros(0, np.int64),
                         np.zeros(0, bool), [], []))
    p = make_query(0)
    p[4, 1] = np.nan
    with pytest.raises(InvalidInputError):
        search(index, p)
    with pytest.raises(InvalidInputError):
        search_brute_force(pool, p)
    with pytest.raises(ShapeError):
        search(index, np.zeros((13, 2)))
    with pytest.raises(InvalidInputError, match="degenerate"):
        search(index, np.full((14, 2), 50.0))
    bad = make_pool(5, seed=0)
    bad.poses[2, 3] = np.nan
    bad.visible[2, 3] = True
    with pytest.raises(InvalidInputError, match="e2"):
        build_index(bad)


def test_joint_without_any_candidate_raises_empty_pool():
    pool = make_pool(10, seed=0, occlusion=0.0)
    pool.visible[:, JOINT_INDEX["head_top"]] = False
    with pytest.raises(EmptyPoolError, match="head_top"):
        search(build_index(pool), make_query(0))


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 60), seed=st.integers(0, 2**31 - 1), occlusion=st.floats(0.0, 0.5),
       jitter=st.floats(0.0, 40.0), duplicates=st.integers(0, 5))
def test_search_equals_brute_force_on_random_pools(n, seed, occlusion, jitter, duplicates):
    """Property: on any pool (random size, occlusion, spread, exact duplicate
    entries) the search returns the brute-force matches, transforms and costs
    bit for bit."""
    base = make_pool(n, seed=seed, occlusion=occlusion, jitter=jitter)
    rng = np.random.default_rng(seed)
    copy = rng.integers(0, n, duplicates)
    pool = Pool(np.concatenate([base.poses, base.poses[copy]]), np.concatenate([base.visible, base.visible[copy]]),
                np.zeros(n + duplicates, np.int64), np.zeros(n + duplicates, bool), [],
                [f"e{k}" for k in range(n + duplicates)])
    p = make_query(seed % 1000)
    try:
        slow = search_brute_force(pool, p)
    except EmptyPoolError:
        with pytest.raises(EmptyPoolError):
            search(build_index(pool), p)
        return
    for a, b in zip(search(build_index(pool), p), slow):
        np.testing.assert_array_equal(a, b)
