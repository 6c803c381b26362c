"""Per-joint pose matching against the annotated 2D pool (paper Eq. 1-3).

For a query pose p (the projected MoCap pose, px of the 220x220 frame) and
each joint j, the matcher returns the pool entry q minimising

    D_j(p, q) = sum_k (w_k^j(p) + w_k^j(q)) * d_E(p_k, q'_k)          (Eq. 2)

where q' = T(q) and T is the 2D similarity (rotation, uniform scale,
translation; no reflection) with T(q_j) = p_j and T(q_i) = p_i, i being the
neighbour of j (``skeleton.NEIGHBOURS``) farthest from p_j in p; equal
distances pick the lowest joint index. In complex numbers,
``q'_k = p_j + (q_k - q_j) * (p_i - p_j) / (q_i - q_j)``.

Weights: ``w_k^j(x) = 1 / d_E(x_k, x_j)`` normalised to sum to 1 over k. The
term k = j is left out of the sum and of the normalisation: its weight would
be 1/0, and its distance is 0 by construction (q'_j = p_j). Distances below
``MIN_DISTANCE_PX`` are raised to it so that coincident joints give a large,
finite weight.

Occlusion (footnote 1 and the choices the paper leaves open):
- q is not a candidate for joint j when q_j or q_i is occluded (the
  alignment needs both), nor when ``|q_i - q_j| < MIN_DISTANCE_PX``.
- An occluded joint k != j of q has no position, so it cannot enter the sum
  as a distance. It is left out of q's weight normalisation (w^j(q) sums to 1
  over q's visible joints) and contributes the fixed term
  ``w_k^j(p) * OCCLUSION_PENALTY_PX`` instead: the query still asks for that
  joint, and q is charged as if it had put it OCCLUSION_PENALTY_PX away.
  Simply dropping the term would make the search prefer heavily occluded
  entries (an entry with only j and i visible would cost 0).

Costs are in px of the query's frame (the 220x220 box for synthesis).

The exact search works in a canonical frame precomputed once per pool
(``build_index``): with ``c(x)_k = (x_k - x_j) / (x_i - x_j)`` (so c_j = 0 and
c_i = 1), ``d_E(p_k, q'_k) = |p_i - p_j| * |c(q)_k - c(p)_k|``; the weights of
q are similarity-invariant, so they are precomputed too. A compiled screen
(``screening``) bounds every candidate's cost from a fixed-point copy of that
frame and keeps those whose lower bound does not exceed the least upper bound;
only they are costed with ``joint_costs``, the float64 reference that
``search_brute_force`` also uses, and the lowest cost wins (ties: lowest pool
index). The result is therefore exactly the brute-force argmin of Eq. 3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.errors import EmptyPoolError, InvalidInputError, ShapeError
from shared.screening import ScreenTable, build_table, join_tables, screen
from shared.skeleton import JOINTS, NEIGHBOURS, NUM_JOINTS
from shared.sources import Pool

#: Floor on joint-to-joint distances (px) in weights and alignments.
MIN_DISTANCE_PX = 1e-3
#: Cost charged per unit of query weight for a joint occluded in the pool entry
#: (px of the query frame). Chosen so that occlusion is neutral: with it, the
#: matched LSPET entries (H3.6M + CMU queries) are occluded as often as the pool
#: (12.4% of joints vs 12.1%; 20.6% at 15 px, 6.4% at 40 px), and their visible
#: joints land a median 10 px from the query's.
OCCLUSION_PENALTY_PX = 25.0

#: The 26 directed (j, i) pairs of connected joints, i.e. every alignment the
#: search can need.
JOINT_PAIRS: tuple[tuple[int, int], ...] = tuple((j, i) for j in range(NUM_JOINTS) for i in NEIGHBOURS[j])
#: NEIGHBOURS as a (14, most) table, each row padded with j itself.
_NEIGHBOUR_TABLE = np.array([list(n) + [j] * (max(map(len, NEIGHBOURS)) - len(n)) for j, n in enumerate(NEIGHBOURS)])


@dataclass(frozen=True)
class PairTable:
    """Precomputed features of the pool for one alignment pair (j, i).

    candidates: (C,) int64 pool indices with q_j, q_i visible and apart.
    span: [start, stop) of their canonical coordinates c(q)_k (module doc)
        and weights w_k^j(q) in ``PoolIndex.screen``.
    """

    candidates: np.ndarray
    span: tuple[int, int]


@dataclass(frozen=True)
class PoolIndex:
    """A pool plus everything the search needs that depends on the pool only.

    Built once per worker with ``build_index``; searched many times.
    pairs: PairTable per directed pair (j, i) in JOINT_PAIRS.
    screen: the candidates of all pairs, quantised for ``screening.screen``,
        pair after pair; rows: (C,) int64 the pool index of each of its rows.
    """

    pool: Pool
    pairs: dict[tuple[int, int], PairTable]
    screen: ScreenTable
    rows: np.ndarray

    def __len__(self) -> int:
        return len(self.pool)


def _as_complex(poses: np.ndarray) -> np.ndarray:
    """(..., 14, 2) px -> (..., 14) complex128 x + iy."""
    poses = np.asarray(poses, np.float64)
    return poses[..., 0] + 1j * poses[..., 1]


def _sum_joints(values: np.ndarray) -> np.ndarray:
    """Sum (..., 14) over joints in a fixed order, so that a batch of one gives
    the same bits as any larger batch (numpy's reductions do not promise that)."""
    total = values[..., 0].copy()
    for k in range(1, values.shape[-1]):
        total = total + values[..., k]
    return total


def joint_weights(poses: np.ndarray, visible: np.ndarray | None, j: int) -> np.ndarray:
    """Eq. 2 weights w_k^j of one or many poses.

    poses: (..., 14, 2) px; visible: (..., 14) bool or None (all visible).
    Returns (..., 14) float64: 1/max(d_E(x_k, x_j), MIN_DISTANCE_PX) over the
    visible k != j, normalised to sum to 1; 0 for k = j and occluded k.
    """
    z = _as_complex(poses)
    keep = np.arange(NUM_JOINTS) != j
    if visible is not None:
        keep = keep & np.asarray(visible, bool)
    return _normalised_inverse(np.abs(z - z[..., j:j + 1]), keep)


def _normalised_inverse(distance: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """1 / max(distance, MIN_DISTANCE_PX) where keep, else 0, normalised over the last axis."""
    inverse = np.where(keep, 1.0 / np.maximum(distance, MIN_DISTANCE_PX), 0.0)
    return inverse / _sum_joints(inverse)[..., None]


def _query_features(p: np.ndarray) -> tuple[np.ndarray, list[int], np.ndarray]:
    """Per-query quantities of every joint at once: (zp (14,) complex,
    farthest neighbour of each j, weights (14, 14) with row j = joint_weights(p, None, j)).

    Element-wise the same operations as joint_weights and farthest_neighbour,
    so the bits agree with them.
    """
    zp = _as_complex(p)
    distance = np.abs(zp[None, :] - zp[:, None])  # [j, k] = |z_k - z_j|
    rows = np.arange(NUM_JOINTS)[:, None]
    # argmax keeps the first maximum: a neighbour before the padding (distance 0 to j itself).
    farthest = _NEIGHBOUR_TABLE[rows[:, 0], np.argmax(distance[rows, _NEIGHBOUR_TABLE], axis=1)]
    return zp, farthest.tolist(), _normalised_inverse(distance, ~np.eye(NUM_JOINTS, dtype=bool))


def farthest_neighbour(pose: np.ndarray, j: int) -> int:
    """The neighbour i of joint j (skeleton.NEIGHBOURS) farthest from pose[j].

    pose: (14, 2) px. Equal distances pick the lowest joint index.
    """
    z = _as_complex(pose)
    return NEIGHBOURS[j][int(np.argmax(np.abs(z[list(NEIGHBOURS[j])] - z[j])))]


def similarity_affine(src_a: np.ndarray, src_b: np.ndarray, dst_a: np.ndarray, dst_b: np.ndarray) -> np.ndarray:
    """(2, 3) float64 similarity taking src_a -> dst_a and src_b -> dst_b.

    All points (2,) px; src_a and src_b must differ. Rotation and uniform scale
    only (no reflection), as a complex multiply: x -> dst_a + (x - src_a) * s.
    """
    sa, sb = complex(*src_a), complex(*src_b)
    da, db = complex(*dst_a), complex(*dst_b)
    s = (db - da) / (sb - sa)
    t = da - s * sa
    return np.array([[s.real, -s.imag, t.real], [s.imag, s.real, t.imag]])


def joint_costs(p: np.ndarray, q: np.ndarray, q_visible: np.ndarray, j: int) -> np.ndarray:
    """Reference D_j(p, q) of Eq. 2 in float64 for a batch of pool poses.

    p: (14, 2) px query; q: (M, 14, 2) px pool poses; q_visible: (M, 14) bool.
    Returns (M,) px. Every q must be a candidate for j (q_j and q_i visible
    and apart, module doc); the result for others is meaningless.
    """
    return _joint_costs(_as_complex(p), farthest_neighbour(p, j), joint_weights(p, None, j), q, q_visible, j)


def _joint_costs(zp: np.ndarray, i: int, wp: np.ndarray, q: np.ndarray, q_visible: np.ndarray,
                 j: int) -> np.ndarray:
    """joint_costs with the query's complex pose zp (14,), neighbour i and
    weights wp (14,) given. Element-wise numpy and a fixed summation order, so
    the bits do not depend on the batch size M."""
    zq = _as_complex(q)
    q_visible = np.asarray(q_visible, bool)
    scale = (zp[i] - zp[j]) / (zq[:, i] - zq[:, j])
    aligned = zp[j] + (zq - zq[:, j:j + 1]) * scale[:, None]
    terms = (wp + joint_weights(q, q_visible, j)) * np.abs(zp - aligned)
    terms = np.where(q_visible, terms, wp * OCCLUSION_PENALTY_PX)
    terms[:, j] = 0.0
    return _sum_joints(terms)


def check_query(p: np.ndarray) -> np.ndarray:
    """Validate a query pose: (14, 2) finite px, every joint's farthest
    neighbour at least MIN_DISTANCE_PX away. Returns it as float64."""
    return _checked_features(p)[0]


def _checked_features(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[int], np.ndarray]:
    """``check_query`` and then ``_query_features``: (p float64, zp, neighbours, weights)."""
    p = np.asarray(p, np.float64)
    if p.shape != (NUM_JOINTS, 2):
        raise ShapeError("query pose", (NUM_JOINTS, 2), p.shape)
    if not np.all(np.isfinite(p)):
        raise InvalidInputError("query pose contains NaN or inf")
    zp, neighbours, weights = _query_features(p)
    for j in np.flatnonzero(np.abs(zp[neighbours] - zp) < MIN_DISTANCE_PX)[:1]:
        raise InvalidInputError(f"degenerate query pose: {JOINTS[j]} coincides with all its neighbours",
                                joint=JOINTS[j])
    return p, zp, neighbours, weights


def _check_pool(pool: Pool) -> tuple[np.ndarray, np.ndarray]:
    """Check a pool's shapes and values; returns (poses (N, 14, 2) float64,
    visible (N, 14) bool). Occluded joints may hold anything (NaN included)."""
    if len(pool) == 0:
        raise EmptyPoolError("the 2D pool is empty")
    poses = np.asarray(pool.poses, np.float64)
    if poses.shape != (len(pool), NUM_JOINTS, 2):
        raise ShapeError("pool.poses", ("N", NUM_JOINTS, 2), poses.shape)
    visible = np.asarray(pool.visible, bool)
    if visible.shape != (len(pool), NUM_JOINTS):
        raise ShapeError("pool.visible", ("N", NUM_JOINTS), visible.shape)
    bad = visible & ~np.all(np.isfinite(poses), axis=-1)
    if bad.any():
        n = int(np.argwhere(bad)[0, 0])
        raise InvalidInputError(f"pool entry {pool.ids[n]} has a visible joint with NaN or inf", entry=pool.ids[n])
    return np.where(visible[..., None], poses, 0.0), visible


def _is_candidate(zq: np.ndarray, visible: np.ndarray, j: int, i: int) -> np.ndarray:
    """(N,) bool: entries that can be aligned for joint j with neighbour i."""
    return visible[:, j] & visible[:, i] & (np.abs(zq[:, i] - zq[:, j]) >= MIN_DISTANCE_PX)


def build_index(pool: Pool) -> PoolIndex:
    """Precompute the pool features of every alignment pair (see PairTable).

    pool: N entries (N, 14, 2) px. Memory: at most 5 * 14 * 26 * N bytes
    (146 MB at N = 80k; less with occlusions). Raises EmptyPoolError for an
    empty pool and InvalidInputError for a visible joint that is not finite.
    """
    poses, visible = _check_pool(pool)
    zq = _as_complex(poses)
    candidates, tables = [], []
    for j in range(NUM_JOINTS):
        weights = joint_weights(poses, visible, j)
        for i in NEIGHBOURS[j]:
            cand = np.flatnonzero(_is_candidate(zq, visible, j, i))
            z = zq[cand]
            canon = (z - z[:, j:j + 1]) / (z[:, i:i + 1] - z[:, j:j + 1])
            candidates.append(cand.astype(np.int64))
            tables.append(build_table(canon, weights[cand], visible[cand]))
    screen_table, spans = join_tables(tables)
    rows = np.concatenate(candidates)
    pairs = {pair: PairTable(candidates=rows[a:b], span=(int(a), int(b))) for pair, (a, b) in zip(JOINT_PAIRS, spans)}
    return PoolIndex(pool=pool, pairs=pairs, screen=screen_table, rows=rows)


def search(index: PoolIndex, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact Eq. 3 search for every joint of a query pose.

    index: from ``build_index``; p: (14, 2) px query pose (220 frame).
    Returns (matches (14,) int64 pool indices, transforms (14, 2, 3) float64
    affines from the matched entry's image px (in the frame of its possibly
    mirrored pose) to the query frame, costs (14,) float64 px). Equal to
    ``search_brute_force`` bit for bit. Raises InvalidInputError for a bad
    query and EmptyPoolError when a joint has no candidate at all.
    """
    p, zp, neighbours, weights_p = _checked_features(p)
    pool_poses = index.pool.poses
    canon_all = (zp[None, :] - zp[:, None]) / (zp[neighbours] - zp)[:, None]  # [j, k] = c(p)_k for joint j
    # Term i is 0 (c(q)_i = c(p)_i = 1): leave it out of the screen.
    screen_w = weights_p.copy()
    screen_w[np.arange(NUM_JOINTS), neighbours] = 0.0
    spans = np.array([index.pairs[j, i].span for j, i in enumerate(neighbours)], np.int64)
    for j in np.flatnonzero(spans[:, 0] == spans[:, 1]):
        raise EmptyPoolError(f"no pool entry shows both {JOINTS[j]} and {JOINTS[neighbours[j]]}", joint=JOINTS[j])
    penalties = OCCLUSION_PENALTY_PX / np.abs(zp[neighbours] - zp)
    kept, counts = screen(index.screen, spans, canon_all, screen_w, penalties)
    entries = index.rows[kept]  # ascending pool indices within each joint
    joints = np.repeat(np.arange(NUM_JOINTS), counts)
    exact = _joint_costs_rows(zp, np.asarray(neighbours), weights_p, pool_poses[entries],
                              index.pool.visible[entries], joints)
    matches = np.empty(NUM_JOINTS, np.int64)
    transforms = np.empty((NUM_JOINTS, 2, 3))
    costs = np.empty(NUM_JOINTS)
    first = 0
    for j, i in enumerate(neighbours):
        last = first + counts[j]
        winner = first + int(np.argmin(exact[first:last]))  # finalists ascend, so ties keep the lowest index
        matches[j], costs[j] = entries[winner], exact[winner]
        q = pool_poses[matches[j]]
        transforms[j] = similarity_affine(q[j], q[i], p[j], p[i])
        first = last
    return matches, transforms, costs


def _joint_costs_rows(zp: np.ndarray, neighbours: np.ndarray, weights_p: np.ndarray, q: np.ndarray,
                      q_visible: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """``_joint_costs`` for rows of different joints in one batch.

    zp: (14,) complex query; neighbours: (14,) its i per joint; weights_p:
    (14, 14) its weights per joint; q: (M, 14, 2) px; q_visible: (M, 14);
    joints: (M,) the joint j of each row. Returns (M,) px with the same bits
    as ``_joint_costs`` row by row: the same element-wise operations in the
    same order, with j, i and the query weights gathered per row.
    """
    rows = np.arange(len(joints))
    others = neighbours[joints]
    zq = _as_complex(q)
    q_visible = np.asarray(q_visible, bool)
    zq_j = zq[rows, joints][:, None]
    scale = (zp[others] - zp[joints]) / (zq[rows, others] - zq[rows, joints])
    aligned = zp[joints][:, None] + (zq - zq_j) * scale[:, None]
    keep = q_visible & (np.arange(NUM_JOINTS) != joints[:, None])
    wp = weights_p[joints]
    terms = (wp + _normalised_inverse(np.abs(zq - zq_j), keep)) * np.abs(zp - aligned)
    terms = np.where(q_visible, terms, wp * OCCLUSION_PENALTY_PX)
    terms[rows, joints] = 0.0
    return _sum_joints(terms)


def search_brute_force(pool: Pool, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The obviously-correct reference of ``search``: loop over joints and
    entries, cost each with ``joint_costs``, keep the first minimum.

    Same arguments (a Pool instead of an index) and results as ``search``.
    Slow (about 30 us per entry and joint): for tests.
    """
    p = check_query(p)
    poses, visible = _check_pool(pool)
    zq = _as_complex(poses)
    matches = np.empty(NUM_JOINTS, np.int64)
    transforms = np.empty((NUM_JOINTS, 2, 3))
    costs = np.empty(NUM_JOINTS)
    for j in range(NUM_JOINTS):
        i = farthest_neighbour(p, j)
        candidate = _is_candidate(zq, visible, j, i)
        best_cost, best_entry = np.inf, -1
        for n in range(len(pool)):
            if not candidate[n]:
                continue
            cost = float(joint_costs(p, pool.poses[n:n + 1], pool.visible[n:n + 1], j)[0])
            if cost < best_cost:
                best_cost, best_entry = cost, n
        if best_entry < 0:
            raise EmptyPoolError(f"no pool entry shows both {JOINTS[j]} and {JOINTS[i]}", joint=JOINTS[j])
        matches[j], costs[j] = best_entry, best_cost
        q = pool.poses[best_entry]
        transforms[j] = similarity_affine(q[j], q[i], p[j], p[i])
    return matches, transforms, costs
