"""The search's screen: bounds on the Eq. 2 cost of every candidate from a
compact fixed-point copy of the pool, and the candidates that may be the
minimum (``matching.search`` then costs only those exactly).

In the canonical frame of an alignment pair (j, i) (``matching`` module doc)
a candidate's cost over the query's |p_i - p_j| is

    sum_k (w_k(p) + w_k(q)) * |c(q)_k - c(p)_k|      (k visible in q)
        + sum_k w_k(p) * penalty                     (k occluded in q).

The table stores c(q)_k as int16 multiples of 2^-COORD_BITS, clipped to the
box [-32, 32), and w_k(q) as a uint8 level floor(w * WEIGHT_LEVELS) (so
level / WEIGHT_LEVELS <= w < (level + 1) / WEIGHT_LEVELS); OCCLUDED marks an
occluded joint. From them one vectorised pass gives, per candidate, a lower
bound of its cost and, where no coordinate was clipped, an upper bound:

- a rounded coordinate is within 2^-(COORD_BITS+1) of the clipped one per
  axis, so the computed distance is within ``DISTANCE_SLACK`` of the
  distance between the clipped points;
- clipping to a box is a projection onto a convex set, which never
  lengthens a distance, so the clipped distance (query clipped too) is at
  most the true one; the true distance of an unclipped candidate is at most
  the computed one plus the slack plus how far clipping moved the query.

Every candidate whose lower bound is at most the least upper bound (with a
relative margin for float32 rounding, ``ROUNDING_MARGIN``, far above the
few ulps a 14-term float32 sum can lose) is kept, in ascending table order.
The exact minimum is always among them; the bounds are a few per cent
apart, so on LSPET about one candidate in ten thousand is.

Memory: 5 bytes per candidate and joint, 12 * 14 * 26 * N / 2.4 in all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

#: Fractional bits of the stored canonical coordinates (int16: |c| < 32).
COORD_BITS = 10
#: Levels of a stored weight in [0, 1]; level OCCLUDED marks an occluded joint.
WEIGHT_LEVELS = 254
OCCLUDED = 255
_LIMIT = 2.0 ** (15 - COORD_BITS)  # the box is [-_LIMIT, _LIMIT - 2^-COORD_BITS]
#: Bound on |computed distance - distance between the clipped points|:
#: rounding (2^-(COORD_BITS+1) per axis, times sqrt 2 = 6.9e-4) plus float32
#: rounding of the query and of the arithmetic (< 1e-5 for |c| < 32).
DISTANCE_SLACK = 7.5e-4
#: Relative margin on the bounds for float32 rounding of the products and sums.
ROUNDING_MARGIN = 2.0 ** -10
#: Absolute margin (canonical units) for the float64 rounding of the exact costs.
ABSOLUTE_MARGIN = 1e-6


@dataclass(frozen=True)
class ScreenTable:
    """The compact pool of one alignment pair: C candidates, 14 joints.

    x, y: (14, C) int16 canonical coordinates in units of 2^-COORD_BITS,
        clipped to the box (module doc); 0 for occluded joints.
    levels: (14, C) uint8 weight levels, OCCLUDED for occluded joints.
    clipped: (C,) bool, True where some visible coordinate was clipped (such
        a candidate has a lower bound only).
    """

    x: np.ndarray
    y: np.ndarray
    levels: np.ndarray
    clipped: np.ndarray


def _clip(values: np.ndarray) -> np.ndarray:
    return np.clip(values, -_LIMIT, _LIMIT - 2.0 ** -COORD_BITS)


def build_table(canon: np.ndarray, weights: np.ndarray, visible: np.ndarray) -> ScreenTable:
    """Quantise one pair's candidates.

    canon: (C, 14) complex128 canonical coordinates c(q)_k (any value where
    occluded); weights: (C, 14) float64 w_k(q) in [0, 1]; visible: (C, 14) bool.
    """
    canon = np.where(visible, canon, 0.0)
    scale = 2.0 ** COORD_BITS
    x, y = _clip(canon.real), _clip(canon.imag)
    clipped = np.any((x != canon.real) | (y != canon.imag), axis=1)
    levels = np.minimum(np.floor(np.clip(weights, 0.0, 1.0) * WEIGHT_LEVELS), WEIGHT_LEVELS - 1)
    return ScreenTable(
        x=np.ascontiguousarray(np.rint(x * scale).T, np.int16),
        y=np.ascontiguousarray(np.rint(y * scale).T, np.int16),
        levels=np.ascontiguousarray(np.where(visible, levels, OCCLUDED).T, np.uint8),
        clipped=clipped,
    )


def screen(table: ScreenTable, canon_p: np.ndarray, weights_p: np.ndarray, penalty: float) -> np.ndarray:
    """Positions (ascending int64) in the table of the candidates that may
    hold the minimum cost.

    canon_p: (14,) complex c(p)_k of the query; weights_p: (14,) float64
    w_k(p), 0 for the joints to leave out (k = j, and k = i, whose term is 0);
    penalty: the occlusion penalty over |p_i - p_j| (canonical units).
    """
    px, py = _clip(canon_p.real), _clip(canon_p.imag)
    shift = np.abs(canon_p - (px + 1j * py)) * (1.0 + ROUNDING_MARGIN)
    return _finalists(table.x, table.y, table.levels, table.clipped, px.astype(np.float32), py.astype(np.float32),
                      shift, weights_p.astype(np.float32), np.float32(penalty),
                      np.empty(table.x.shape[1], np.float32))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _finalists(xs, ys, levels, clipped, px, py, shift, wp, penalty, lower):  # pragma: no cover - compiled
    """The positions whose lower bound is within the margins of an upper bound
    on the minimum: that of the unclipped candidate with the least lower bound.

    lower[n] gets sum_k (w_k(p) + level_k / WEIGHT_LEVELS) * distance_k (the
    occlusion term where occluded); the true cost is at least lower[n] -
    DISTANCE_SLACK * total, total bounding the sum of the weights (those of
    p plus at most 1 for those of q). -1 in the threshold's place: none kept
    can be ruled out (every candidate clipped), all are returned.
    """
    _lower_sums(xs, ys, levels, px, py, wp, penalty, lower)
    count = lower.shape[0]
    best, best_n = np.inf, -1
    for n in range(count):
        if not clipped[n] and lower[n] < best:
            best, best_n = lower[n], n
    if best_n < 0:
        return np.arange(count)
    upper = _upper_bound(xs, ys, levels, px, py, shift, wp, penalty, best_n)
    total = 1.0 + np.sum(wp.astype(np.float64))
    threshold = upper * (1.0 + ROUNDING_MARGIN) + ABSOLUTE_MARGIN + DISTANCE_SLACK * total
    floor = 1.0 - ROUNDING_MARGIN
    kept = 0
    for n in range(count):
        if lower[n] * floor <= threshold:
            kept += 1
    out = np.empty(kept, np.int64)
    kept = 0
    for n in range(count):
        if lower[n] * floor <= threshold:
            out[kept] = n
            kept += 1
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _lower_sums(xs, ys, levels, px, py, wp, penalty, lower):  # pragma: no cover - compiled
    """lower[n] = the weighted distance sum of ``_finalists`` for every candidate.

    The inner loop runs over one-dimensional rows, and computes the term
    before it selects: LLVM vectorises that, and not a conditional
    expression that holds the arithmetic (five times slower).
    """
    num_joints, count = xs.shape
    step = np.float32(2.0 ** -COORD_BITS)
    unit = np.float32(1.0 / WEIGHT_LEVELS)
    lower[:] = 0.0
    for k in range(num_joints):
        w = wp[k]
        if w == 0.0:
            continue
        occluded_term = w * penalty
        row_x, row_y, row_level = xs[k], ys[k], levels[k]
        qx, qy = px[k], py[k]
        for n in range(count):
            dx = np.float32(row_x[n]) * step - qx
            dy = np.float32(row_y[n]) * step - qy
            term = (w + np.float32(row_level[n]) * unit) * np.sqrt(dx * dx + dy * dy)
            lower[n] += term if row_level[n] != OCCLUDED else occluded_term


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _upper_bound(xs, ys, levels, px, py, shift, wp, penalty, n):  # pragma: no cover - compiled
    """An upper bound (float64) of the cost of unclipped candidate n (module doc)."""
    step = 2.0 ** -COORD_BITS
    unit = 1.0 / WEIGHT_LEVELS
    total = 0.0
    for k in range(xs.shape[0]):
        w = np.float64(wp[k])
        if w == 0.0:
            continue
        if levels[k, n] == OCCLUDED:
            total += w * penalty
            continue
        dx = xs[k, n] * step - px[k]
        dy = ys[k, n] * step - py[k]
        total += (w + (levels[k, n] + 1.0) * unit) * (np.sqrt(dx * dx + dy * dy) + DISTANCE_SLACK + shift[k])
    return total
