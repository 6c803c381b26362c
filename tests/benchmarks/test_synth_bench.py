"""The synthesis benchmark's naive reference search: the same argmin as the
brute-force reference of Eq. 3 on small pools."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.synth_bench import NaiveSearch, resize_pool, synthetic_pool
from shared.matching import search_brute_force


@pytest.mark.parametrize("seed", [0, 1])
def test_naive_search_finds_the_brute_force_matches(seed):
    rng = np.random.default_rng(seed)
    pool = synthetic_pool(150, rng)
    naive = NaiveSearch(pool)
    for _ in range(3):
        p = pool.poses[rng.integers(len(pool))].astype(np.float64) + rng.normal(0, 6, (14, 2))
        np.testing.assert_array_equal(naive(p), search_brute_force(pool, p)[0])


def test_resize_pool_takes_the_first_entries_or_adds_jittered_replicas():
    rng = np.random.default_rng(0)
    pool = synthetic_pool(40, rng)
    small = resize_pool(pool, 10, rng)
    np.testing.assert_array_equal(small.poses, pool.poses[:10])
    large = resize_pool(pool, 100, rng)
    assert len(large) == 100 and large.ids[:40] == pool.ids
    np.testing.assert_array_equal(large.poses[:40], pool.poses)
    shift = np.abs(large.poses[40:] - pool.poses[[int(i.split("#")[0].split("/")[1]) for i in large.ids[40:]]])
    assert 0 < shift.mean() < 3.0
