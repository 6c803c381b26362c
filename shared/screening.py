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
occluded joint. From them a candidate's cost has a lower bound and, where
no coordinate was clipped, an upper bound:

- a rounded coordinate is within 2^-(COORD_BITS+1) of the clipped one per
  axis, so the computed distance is within ``DISTANCE_SLACK`` of the
  distance between the clipped points;
- clipping to a box is a projection onto a convex set, which never
  lengthens a distance, so the clipped distance (query clipped too) is at
  most the true one; the true distance of an unclipped candidate is at most
  the computed one plus the slack plus how far clipping moved the query.

One vectorised pass gives every candidate its lower bound; the unclipped
candidate with the least one gives the upper bound, and every candidate
whose lower bound is at most that (with a relative margin for float32
rounding, ``ROUNDING_MARGIN``, far above the few ulps a 14-term float32 sum
can lose) is kept, in ascending table order. The exact minimum is always
among them; the bounds are a few per cent
apart, so on LSPET about one candidate in ten thousand is. The tables of
all pairs lie end to end in one ScreenTable, and one compiled call screens
the spans of the 14 joints of a query.

Memory: 5 bytes per candidate and joint, at most 5 * 14 * 26 * N bytes for a
pool of N (146 MB at N = 80k), against 12 for the float32 coordinates and
weights.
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
    """Compact candidates, C in all, 14 joints each (one pair's, or several
    pairs' end to end).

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


def join_tables(tables: list[ScreenTable]) -> tuple[ScreenTable, np.ndarray]:
    """The tables end to end, and (len(tables), 2) int64 [start, stop) of each."""
    sizes = [len(t.clipped) for t in tables]
    stops = np.cumsum(sizes, dtype=np.int64)
    joined = ScreenTable(*(np.concatenate([getattr(t, f) for t in tables], axis=-1)
                           for f in ("x", "y", "levels", "clipped")))
    return joined, np.stack([stops - sizes, stops], axis=1)


def screen(table: ScreenTable, spans: np.ndarray, canon_p: np.ndarray, weights_p: np.ndarray,
           penalties: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The candidates that may hold the minimum cost, for several queries at once.

    spans: (J, 2) [start, stop) in the table of each query's candidates;
    canon_p: (J, 14) complex c(p)_k of each; weights_p: (J, 14) float64
    w_k(p), 0 for the joints to leave out (k = j, and k = i, whose term is 0);
    penalties: (J,) the occlusion penalty over |p_i - p_j| (canonical units).
    Returns (positions in the table, ascending within each query's span,
    all queries' end to end; (J,) int64 how many each).
    """
    px, py = _clip(canon_p.real), _clip(canon_p.imag)
    shift = np.abs(canon_p - (px + 1j * py)) * (1.0 + ROUNDING_MARGIN)
    longest = int(np.max(spans[:, 1] - spans[:, 0]))
    return _screen_spans(table.x, table.y, table.levels, table.clipped, np.ascontiguousarray(spans, np.int64),
                         px.astype(np.float32), py.astype(np.float32), shift, weights_p.astype(np.float32),
                         np.asarray(penalties, np.float32), np.empty(longest, np.float32))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _screen_spans(xs, ys, levels, clipped, spans, px, py, shift, wp, penalties, lower):  # pragma: no cover - compiled
    """``screen``: each span's finalists (``_finalists``), end to end."""
    kept = np.empty(1024, np.int64)
    counts = np.zeros(spans.shape[0], np.int64)
    total = 0
    for q in range(spans.shape[0]):
        start, stop = spans[q, 0], spans[q, 1]
        found = _finalists(xs, ys, levels, clipped, start, stop, px[q], py[q], shift[q], wp[q], penalties[q], lower)
        if total + found.shape[0] > kept.shape[0]:
            grown = np.empty(2 * (total + found.shape[0]), np.int64)
            grown[:total] = kept[:total]
            kept = grown
        kept[total:total + found.shape[0]] = found
        counts[q] = found.shape[0]
        total += found.shape[0]
    return kept[:total], counts


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _finalists(xs, ys, levels, clipped, start, stop, px, py, shift, wp, penalty, lower):  # pragma: no cover - compiled
    """The positions in [start, stop) whose lower bound is within the margins
    of an upper bound on the minimum: that of the unclipped candidate with
    the least lower bound.

    lower[n - start] gets sum_k (w_k(p) + level_k / WEIGHT_LEVELS) *
    distance_k (the occlusion term where occluded); the true cost is at
    least that minus DISTANCE_SLACK * total, total bounding the sum of the
    weights (those of p plus at most 1 for those of q). When every candidate
    is clipped, none can be ruled out and all are returned.
    """
    _lower_sums(xs, ys, levels, start, stop, px, py, wp, penalty, lower)
    count = stop - start
    best, best_n = np.inf, -1
    for n in range(count):
        if not clipped[start + n] and lower[n] < best:
            best, best_n = lower[n], start + n
    if best_n < 0:
        return np.arange(start, stop)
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
            out[kept] = start + n
            kept += 1
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _lower_sums(xs, ys, levels, start, stop, px, py, wp, penalty, lower):  # pragma: no cover - compiled
    """lower[n - start] = the weighted distance sum of ``_finalists`` for
    every candidate n in [start, stop).

    The inner loop runs over one-dimensional rows, and computes the term
    before it selects: LLVM vectorises that, and not a conditional
    expression that holds the arithmetic (five times slower).
    """
    step = np.float32(2.0 ** -COORD_BITS)
    unit = np.float32(1.0 / WEIGHT_LEVELS)
    count = stop - start
    lower[:count] = 0.0
    for k in range(xs.shape[0]):
        w = wp[k]
        if w == 0.0:
            continue
        occluded_term = w * penalty
        # One-dimensional slices of rows: numba proves them contiguous
        # (not xs[k, start:stop]), and LLVM vectorises the loop.
        row_x, row_y, row_level = xs[k][start:stop], ys[k][start:stop], levels[k][start:stop]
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
