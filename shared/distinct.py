"""The paper's rule for a pose library: every kept pose differs from every other by >= 5 cm at some joint.

``align_poses`` removes the heading (poses that differ only in it count as
the same pose) and ``select_distinct_poses`` keeps the greedy, exact subset.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import cKDTree

from shared.errors import InvalidInputError, ShapeError
from shared.skeleton import JOINT_INDEX, NUM_JOINTS, torso_centre


def align_poses(poses: np.ndarray) -> np.ndarray:
    """Torso-centre poses and turn them about z so the hips line points along +x.

    poses: (N, 14, 3) mm, world frame (z up). Returns (N, 14, 3) float64 with
    the torso centre at the origin and ``l_hip - r_hip`` along +x (in the xy
    plane), so that the person faces -y: towards the camera at azimuth 0. Only
    the heading is removed (no tilt), and views are drawn uniformly in azimuth
    later, so this loses nothing; it makes poses that differ only in heading
    count as the same pose.
    """
    if poses.ndim != 3 or poses.shape[1:] != (NUM_JOINTS, 3):
        raise ShapeError("poses", ("N", NUM_JOINTS, 3), poses.shape)
    centred = poses - torso_centre(poses)[:, None, :]
    hips = centred[:, JOINT_INDEX["l_hip"]] - centred[:, JOINT_INDEX["r_hip"]]
    angle = -np.arctan2(hips[:, 1], hips[:, 0])
    c, s = np.cos(angle), np.sin(angle)
    out = centred.copy()
    out[..., 0] = c[:, None] * centred[..., 0] - s[:, None] * centred[..., 1]
    out[..., 1] = s[:, None] * centred[..., 0] + c[:, None] * centred[..., 1]
    return out


def _close_pairs(poses: np.ndarray, i: np.ndarray, j: np.ndarray, radius: float) -> np.ndarray:
    """(P,) bool: do poses[i[p]] and poses[j[p]] have every joint closer than radius (mm)?"""
    close = np.empty(len(i), dtype=bool)
    step = 1 << 16  # bounds the (step, 14, 3) temporary
    for s in range(0, len(i), step):
        d = poses[i[s:s + step]] - poses[j[s:s + step]]
        close[s:s + step] = np.einsum("pjk,pjk->pj", d, d).max(axis=1) < radius * radius
    return close


def _flatten_neighbours(lists: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(query index, neighbour index) arrays from cKDTree.query_ball_point's lists."""
    lengths = np.fromiter((len(x) for x in lists), dtype=np.intp, count=len(lists))
    qi = np.repeat(np.arange(len(lists)), lengths)
    ni = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.intp, count=int(lengths.sum()))
    return qi, ni


def select_distinct_poses(poses: np.ndarray, min_distance_mm: float = 50.0, block_size: int = 2048,
                          index_dims: int = 8) -> np.ndarray:
    """Greedy subset in which every two poses differ by >= min_distance_mm at some joint.

    poses: (N, 14, 3) mm, already aligned (see ``align_poses``). Poses are taken
    in order: a pose is kept unless an already kept pose has *every* joint
    closer than min_distance_mm (Euclidean, per joint) to it. Hence for every
    kept pair the largest per-joint distance is >= min_distance_mm, and every
    dropped pose lies within min_distance_mm, at all joints, of a kept pose
    (the subset is maximal). Returns the kept indices (K,), increasing.

    Speed (exact result, not approximate): two poses can only be close if each
    of their coordinates differs by at most the radius, so a kd-tree with the
    Chebyshev metric over the ``index_dims`` coordinates of largest variance
    (of the 42) finds a superset of the close pairs cheaply, and the exact
    per-joint test runs on those candidates only. Poses go in blocks of
    block_size: a block is first tested against the poses kept from earlier
    blocks (in a few kd-trees whose sizes grow geometrically, so each kept pose
    is re-indexed O(log N) times), then greedily within itself.
    Raises ShapeError, and InvalidInputError for non-finite poses.
    """
    if poses.ndim != 3 or poses.shape[1:] != (NUM_JOINTS, 3):
        raise ShapeError("poses", ("N", NUM_JOINTS, 3), poses.shape)
    if not np.all(np.isfinite(poses)):
        raise InvalidInputError("poses contain NaN or inf; drop them before selection")
    if not min_distance_mm > 0:
        raise InvalidInputError(f"min_distance_mm must be positive, got {min_distance_mm}")
    if len(poses) == 0:
        return np.empty(0, dtype=np.intp)
    poses = np.asarray(poses, dtype=np.float64)
    flat = poses.reshape(len(poses), -1)
    keys = flat[:, np.sort(np.argsort(-flat.var(axis=0), kind="stable")[:max(1, index_dims)])]
    r = float(min_distance_mm)
    forest: list[tuple[cKDTree, np.ndarray]] = []  # (tree, kept pose indices), sizes decreasing
    kept_all: list[np.ndarray] = []
    for start in range(0, len(poses), block_size):
        block = np.arange(start, min(start + block_size, len(poses)))
        alive = np.ones(len(block), dtype=bool)
        for tree, members in forest:
            cand = block[alive]
            if not len(cand):
                break
            qi, ni = _flatten_neighbours(tree.query_ball_point(keys[cand], r, p=np.inf))
            close = _close_pairs(poses, cand[qi], members[ni], r)
            alive[cand[np.unique(qi[close])] - start] = False
        kept = _select_within_block(poses, keys, block[alive], r)
        kept_all.append(kept)
        if len(kept):
            forest.append((cKDTree(keys[kept]), kept))
            while len(forest) > 1 and 2 * len(forest[-1][1]) > len(forest[-2][1]):
                merged = np.concatenate([forest[-2][1], forest[-1][1]])
                forest[-2:] = [(cKDTree(keys[merged]), merged)]
    return np.sort(np.concatenate(kept_all))


def _select_within_block(poses: np.ndarray, keys: np.ndarray, idx: np.ndarray, r: float) -> np.ndarray:
    """Greedy selection among poses[idx] alone, in order; returns the kept subset of idx."""
    if len(idx) < 2:
        return idx
    pairs = cKDTree(keys[idx]).query_pairs(r, p=np.inf, output_type="ndarray")
    if len(pairs):
        pairs = pairs[_close_pairs(poses, idx[pairs[:, 0]], idx[pairs[:, 1]], r)]
    if not len(pairs):
        return idx
    lo, hi = pairs.min(axis=1), pairs.max(axis=1)
    order = np.argsort(lo, kind="stable")
    lo, hi = lo[order], hi[order]
    bounds = np.searchsorted(lo, np.arange(len(idx) + 1))
    dropped = np.zeros(len(idx), dtype=bool)
    for i in np.unique(lo):  # ascending: a pose still standing here is kept
        if not dropped[i]:
            dropped[hi[bounds[i]:bounds[i + 1]]] = True
    return idx[~dropped]
