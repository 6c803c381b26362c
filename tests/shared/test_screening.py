"""The search's screen: the cost minimum always survives it, on random pools."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.screening import build_table, join_tables, screen
from shared.skeleton import NUM_JOINTS

J, I = 0, 1  # the joint and its alignment neighbour: c_j = 0, c_i = 1, both visible


def random_pair(rng: np.random.Generator, count: int, occlusion: float, spread: float, wild: float):
    """count candidates of one pair: canonical coordinates (a few far out of
    the fixed-point box), Eq. 2 weights normalised over the visible k != j."""
    canon = rng.normal(0, spread, (count, NUM_JOINTS)) + 1j * rng.normal(0, spread, (count, NUM_JOINTS))
    far = rng.random((count, NUM_JOINTS)) < wild
    canon[far] *= 10.0 ** rng.uniform(1.5, 6, far.sum())
    canon[:, J], canon[:, I] = 0.0, 1.0
    visible = rng.random((count, NUM_JOINTS)) > occlusion
    visible[:, [J, I]] = True
    keep = visible.copy()
    keep[:, J] = False
    inverse = np.where(keep, 1.0 / np.maximum(np.abs(canon), 1e-3), 0.0)
    return canon, inverse / inverse.sum(axis=1, keepdims=True), visible


def exact_costs(canon, weights, visible, canon_p, weights_p, penalty):
    """Float64 cost over |p_i - p_j| of every candidate (screening module doc)."""
    terms = np.where(visible, (weights_p + weights) * np.abs(canon - canon_p), weights_p * penalty)
    return terms.sum(axis=1)


@settings(max_examples=60, deadline=None)
@given(count=st.integers(1, 400), seed=st.integers(0, 2**31 - 1), occlusion=st.floats(0.0, 0.6),
       spread=st.floats(0.05, 3.0), wild=st.floats(0.0, 0.05), duplicates=st.integers(0, 5))
def test_the_minimum_and_its_ties_survive_the_screen(count, seed, occlusion, spread, wild, duplicates):
    """Property: on any pool (spread, occlusion, coordinates clipped by the
    fixed-point box, exact duplicates) every candidate of least exact cost is
    kept, in ascending order, and so is the query's own copy."""
    rng = np.random.default_rng(seed)
    canon, weights, visible = random_pair(rng, count, occlusion, spread, wild)
    copy = rng.integers(0, count, duplicates)
    canon, weights, visible = (np.concatenate([a, a[copy]]) for a in (canon, weights, visible))
    canon_p = canon[rng.integers(len(canon))] + rng.normal(0, 0.05, NUM_JOINTS) * (rng.random() < 0.5)
    canon_p[J], canon_p[I] = 0.0, 1.0
    weights_p = rng.random(NUM_JOINTS)
    weights_p[[J, I]] = 0.0
    weights_p /= weights_p.sum()
    penalty = rng.uniform(0.1, 2.0)
    table, spans = join_tables([build_table(canon, weights, visible)])
    kept, counts = screen(table, spans, canon_p[None], weights_p[None], np.array([penalty]))
    assert counts.tolist() == [len(kept)] and np.all(np.diff(kept) > 0)
    costs = exact_costs(canon, weights, visible, canon_p, weights_p, penalty)
    assert set(np.flatnonzero(costs == costs.min())) <= set(kept.tolist())


def test_the_screen_keeps_few_of_a_spread_pool_and_spans_stay_apart():
    rng = np.random.default_rng(3)
    first, second = random_pair(rng, 2000, 0.1, 1.0, 0.0), random_pair(rng, 500, 0.1, 1.0, 0.0)
    table, spans = join_tables([build_table(*first), build_table(*second)])
    assert spans.tolist() == [[0, 2000], [2000, 2500]]
    canon_p = np.stack([first[0][17], second[0][3]])
    weights_p = np.full((2, NUM_JOINTS), 1.0 / (NUM_JOINTS - 2))
    weights_p[:, [J, I]] = 0.0
    kept, counts = screen(table, spans, canon_p, weights_p, np.array([0.5, 0.5]))
    # Each query's own entry (cost 0) and hardly any other.
    assert counts.tolist() == [1, 1] and kept.tolist() == [17, 2003]
