"""MoCap-guided mosaic (paper section 2.1): aligned images, probability maps,
index map.

For each joint j the matcher gives a pool entry and a similarity T_j into the
220x220 frame. This module

1. warps the entry's image into the frame (``warp_entry``; a mirrored entry
   is warped from its stored image with the mirror folded into the affine,
   never flipped in memory) and marks which pixels the source image covers
   (``coverage_mask``);
2. builds the probability maps p_j[u, v] (``probability_maps``): the Delaunay
   triangulation of the aligned joints q'_k of that match, vertex values
   ``exp(-d_E(p_k, q'_k)^2 / SIGMA_PX^2)`` (``map_vertices``), barycentric
   interpolation inside the triangles, and outside their hull the value of the
   nearest hull point (constant along the outward normal). The body's flesh
   sticks out of the joints' hull (arms, head, feet), so a map must carry its
   hull-edge value across the edge; far out, the background next to a part
   comes from the image that matched that part best, and the blending's wide
   windows there (blending.py) soften the resulting seams;
3. takes ``index[u, v] = argmax_j p_j[u, v]`` among the images that cover the
   pixel (``index_map``) and copies pixels by it (``compose_mosaic``).

Choices where the paper is silent:
- SIGMA_PX = 15 px of the 220 frame. The best matches' visible joints land a
  median 10 px from the query's (LSPET pool, H3.6M + CMU queries), which gives
  them exp(-(10/15)^2) = 0.64; a joint 30 px off (a thigh's length is ~40 px)
  gets 0.02, so the maps separate good local matches from poor ones.
- A joint occluded in the matched entry has no aligned position: its vertex is
  put at the query joint p_k with value 0, since that image cannot show joint
  k where the synthetic pose needs it.
- Pixels where the warped image falls outside its source are not eligible
  (the warp replicates border pixels there, which is no real content); where
  no image covers a pixel, the plain argmax decides.
- Maps may be evaluated on a grid of ``step`` px and bilinearly upsampled:
  they are piecewise linear, so this only rounds them near triangle edges
  and hull corners (synthesis uses step 4; tests bound the difference).
"""

from __future__ import annotations

import cv2
import numba
import numpy as np
from scipy.spatial import Delaunay, QhullError

from shared.camera import CROP_SIZE, apply_affine
from shared.errors import InvalidInputError

SIGMA_PX = 15.0
#: Sub-pixel bits used to rasterise triangles (cv2.fillConvexPoly ``shift``).
_SHIFT_BITS = 4


def mirror_affine(width: int) -> np.ndarray:
    """(2, 3) affine from a stored image's px to its mirror's: x -> width - 1 - x.

    Matches ``sources.mirror_pose`` (pixel centres onto pixel centres of
    ``image[:, ::-1]``).
    """
    return np.array([[-1.0, 0.0, width - 1.0], [0.0, 1.0, 0.0]])


def compose_affines(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """(2, 3) affine of ``outer(inner(x))`` for two (2, 3) affines."""
    return np.hstack([outer[:, :2] @ inner[:, :2], outer[:, :2] @ inner[:, 2:] + outer[:, 2:]])


def source_affine(transform: np.ndarray, width: int, mirrored: bool) -> np.ndarray:
    """The (2, 3) affine from the *stored* image px into the frame.

    transform: (2, 3) from the entry's own (possibly mirrored) frame, as
    ``matching.search`` returns; width: the stored image's width px.
    """
    return compose_affines(transform, mirror_affine(width)) if mirrored else np.asarray(transform, np.float64)


def warp_entry(image: np.ndarray, affine: np.ndarray, size: int = CROP_SIZE,
               box: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """Warp a stored (H, W, 3) uint8 image into the size x size frame.

    affine: (2, 3) from ``source_affine``. Bilinear; border pixels are
    replicated (see ``coverage_mask`` for where the content is real).
    box: (x0, y0, x1, y1) to warp only the frame pixels [y0:y1, x0:x1];
    returns that (y1 - y0, x1 - x0, 3) part, equal to the same slice of the
    whole warp. Default: the whole (size, size, 3) frame.
    """
    x0, y0, x1, y1 = box if box is not None else (0, 0, size, size)
    shifted = np.asarray(affine, np.float64) - np.array([[0.0, 0.0, x0], [0.0, 0.0, y0]])
    return cv2.warpAffine(image, shifted, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)


def coverage_masks(image_shapes: list[tuple[int, ...]], affines: list[np.ndarray], size: int = CROP_SIZE) -> np.ndarray:
    """(n, size, size) bool: ``coverage_mask`` of each image, drawn into one array."""
    masks = np.zeros((len(affines), size, size), np.uint8)
    for mask, shape, affine in zip(masks, image_shapes, affines):
        _draw_coverage(mask, shape, affine)
    return masks.view(bool)


def coverage_mask(image_shape: tuple[int, ...], affine: np.ndarray, size: int = CROP_SIZE) -> np.ndarray:
    """(size, size) bool: frame pixels whose source point lies in the image.

    image_shape: (H, W, ...) of the stored image; affine: (2, 3) as for
    ``warp_entry``. The covered region is the parallelogram image of the
    source rectangle [0, W-1] x [0, H-1].
    """
    mask = np.zeros((size, size), np.uint8)
    _draw_coverage(mask, image_shape, affine)
    return mask.astype(bool)


def _draw_coverage(mask: np.ndarray, image_shape: tuple[int, ...], affine: np.ndarray) -> None:
    """Set mask (size, size) uint8 to 1 where ``coverage_mask`` is True."""
    h, w = image_shape[:2]
    corners = apply_affine(np.array([[0.0, 0.0], [w - 1.0, 0.0], [w - 1.0, h - 1.0], [0.0, h - 1.0]]), affine)
    cv2.fillConvexPoly(mask, np.round(corners * (1 << _SHIFT_BITS)).astype(np.int32), 1, cv2.LINE_8, _SHIFT_BITS)


def map_vertices(p: np.ndarray, aligned: np.ndarray, visible: np.ndarray,
                 sigma: float = SIGMA_PX) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and vertex values of one match's probability map.

    p: (14, 2) px query pose; aligned: (..., 14, 2) px, the match's joints
    under its similarity (q'); visible: (..., 14) bool, the match's
    visibility. Returns (vertices (..., 14, 2) px, values (..., 14) float64):
    q'_k with exp(-d_E(p_k, q'_k)^2 / sigma^2) for visible k, p_k with 0 for
    occluded k.
    """
    visible = np.asarray(visible, bool)
    d2 = np.sum((np.asarray(p, np.float64) - aligned) ** 2, axis=-1)
    vertices = np.where(visible[..., None], aligned, p)
    values = np.where(visible, np.exp(-d2 / sigma ** 2), 0.0)
    return vertices, values


def _triangle_planes(points: np.ndarray, simplices: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(T, 3) coefficients (a, b, c) with value = a*x + b*y + c on each triangle:
    the plane through its three (x, y, value) vertices, which is exactly
    barycentric interpolation.

    points: (m, 2); simplices: (T, 3) vertex indices; values: (m,). Closed
    form (Cramer's rule) rather than Delaunay.transform, whose LAPACK calls
    wake OpenBLAS's thread pool for every map; compiled, as numpy's per-call
    cost dominates at twenty triangles. A degenerate triangle (zero area)
    gets the mean of its vertex values.
    """
    planes = np.empty((len(simplices), 3))
    _fit_planes(np.ascontiguousarray(points, np.float64), np.ascontiguousarray(simplices, np.int64),
                np.ascontiguousarray(values, np.float64), planes)
    return planes


@numba.njit(cache=True, nogil=True)
def _fit_planes(points, simplices, values, planes):  # pragma: no cover - compiled
    """planes[t] = (a, b, c) of triangle t (``_triangle_planes``), one IEEE
    operation at a time as numpy would do them."""
    for t in range(simplices.shape[0]):
        i0, i1, i2 = simplices[t, 0], simplices[t, 1], simplices[t, 2]
        e1x, e1y = points[i1, 0] - points[i0, 0], points[i1, 1] - points[i0, 1]
        e2x, e2y = points[i2, 0] - points[i0, 0], points[i2, 1] - points[i0, 1]
        d1, d2 = values[i1] - values[i0], values[i2] - values[i0]
        det = e1x * e2y - e2x * e1y
        if abs(det) > 1e-9:
            a = (d1 * e2y - d2 * e1y) / det
            b = (e1x * d2 - e2x * d1) / det
            planes[t, 0], planes[t, 1] = a, b
            planes[t, 2] = values[i0] - a * points[i0, 0] - b * points[i0, 1]
        else:
            planes[t, 0], planes[t, 1] = 0.0, 0.0
            planes[t, 2] = (values[i0] + values[i1] + values[i2]) / 3.0


def _rasterise_pieces(points: np.ndarray, values: np.ndarray, labels: np.ndarray,
                      first_label: int) -> np.ndarray:
    """Draw one map's hull pieces into ``labels`` (g, g) int32, in grid px.

    Pieces are the Delaunay triangles of ``points`` (m, 2), labelled
    first_label, first_label + 1, ...; when the points span no triangle, each
    in-grid point is a one-pixel piece. Returns the pieces' (P, 3) planes.
    """
    try:
        tri = Delaunay(points)
    except (QhullError, ValueError):
        tri = None
    if tri is not None and len(tri.simplices):
        corners = np.round(points * (1 << _SHIFT_BITS)).astype(np.int32)[tri.simplices]  # (T, 3, 2)
        for t, corner in enumerate(corners, first_label):
            cv2.fillConvexPoly(labels, corner, t, cv2.LINE_8, _SHIFT_BITS)
        return _triangle_planes(points, tri.simplices, values)
    g = labels.shape[0]
    for k in np.flatnonzero(np.all((points >= -0.5) & (points < g - 0.5), axis=1)):
        u, v = np.round(points[k]).astype(int)
        labels[v, u] = first_label + k
    return np.column_stack([np.zeros((len(values), 2)), values])


def probability_maps(vertices: np.ndarray, values: np.ndarray, size: int = CROP_SIZE, step: int = 1) -> np.ndarray:
    """Probability maps of n matches: barycentric interpolation of the vertex
    values over each match's Delaunay triangles, extended outside the hull by
    the value of the nearest hull point.

    vertices: (n, m, 2) px in the size x size frame (may lie outside it);
    values: (n, m). step: evaluate at the centres of step x step blocks and
    upsample bilinearly (1 = every pixel; size must be a multiple of step).
    Returns (n, size, size) float32.
    When a match's vertices span no triangle (collinear), its value is that of
    the nearest vertex inside the frame, or the largest vertex value if none
    is inside.
    """
    vertices = np.asarray(vertices, np.float64)
    values = np.asarray(values, np.float64)
    n = len(values)
    if size % step:
        raise InvalidInputError(f"map size {size} is not a multiple of step {step}")
    grid = size // step
    # Grid px: sample (a, b) sits at the centre of a step x step block, frame
    # px step * (a, b) + (step - 1) / 2, which is where cv2.resize puts it.
    points = (vertices - (step - 1) / 2.0) / step
    labels = np.zeros((n, grid, grid), np.int32)
    planes = [np.zeros((1, 3))]  # label 0: not drawn
    for j in range(n):
        planes.append(_rasterise_pieces(points[j], values[j], labels[j], sum(len(p) for p in planes)))
    table = np.vstack(planes).astype(np.float32)
    out = np.empty(labels.shape, np.float32)
    _evaluate_planes(table, labels, out)
    outside = labels == 0
    for j in range(n):
        if not outside[j].any():
            continue
        if outside[j].all():
            out[j] = values[j].max()
            continue
        # Nearest drawn pixel of every other pixel; DIST_LABEL_PIXEL numbers
        # the zero pixels 1, 2, ... in scan order.
        _, nearest = cv2.distanceTransformWithLabels(outside[j].view(np.uint8), cv2.DIST_L2, 5,
                                                     labelType=cv2.DIST_LABEL_PIXEL)
        _fill_from_nearest(out[j], outside[j].view(np.uint8), nearest)
    # Rasterised edge pixels may sit a fraction of a pixel outside their triangle.
    np.clip(out, min(0.0, values.min()), max(1.0, values.max()), out=out)
    if step == 1:
        return out
    full = np.empty((n, size, size), np.float32)
    for j in range(n):
        cv2.resize(out[j], (size, size), dst=full[j], interpolation=cv2.INTER_LINEAR)
    return full


@numba.njit(cache=True, nogil=True)
def _fill_from_nearest(out, outside, nearest):  # pragma: no cover - compiled
    """out[v, u] = the value of drawn pixel number nearest[v, u] (1, 2, ...
    in scan order) wherever outside[v, u]."""
    h, w = out.shape
    drawn = np.empty(h * w, np.float32)
    count = 0
    for v in range(h):
        for u in range(w):
            if not outside[v, u]:
                drawn[count] = out[v, u]
                count += 1
    for v in range(h):
        for u in range(w):
            if outside[v, u]:
                out[v, u] = drawn[nearest[v, u] - 1]


@numba.njit(cache=True, nogil=True)
def _evaluate_planes(table, labels, out):  # pragma: no cover - compiled
    """out[j, v, u] = a*u + b*v + c with (a, b, c) = table[labels[j, v, u]]:
    planes in grid px, like the points they were fitted to; float32, in
    numpy's order of operations ((a*u + b*v) + c)."""
    n, h, w = labels.shape
    for j in range(n):
        for v in range(h):
            y = np.float32(v)
            for u in range(w):
                k = labels[j, v, u]
                out[j, v, u] = table[k, 0] * np.float32(u) + table[k, 1] * y + table[k, 2]


def index_map(maps: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """index[u, v] = argmax_j of maps[j, u, v] among the covering images.

    maps: (n, H, W) float in [0, 1]; covered: (n, H, W) bool. Where no image
    covers a pixel, the argmax over all. Ties pick the lowest j. Returns
    (H, W) int64.
    """
    maps = np.ascontiguousarray(maps, np.float32)
    index = np.empty(maps.shape[1:], np.int64)
    _argmax_covering(maps, np.ascontiguousarray(covered, np.bool_).view(np.uint8), index)
    return index


@numba.njit(cache=True, nogil=True)
def _argmax_covering(maps, covered, index):  # pragma: no cover - compiled
    """index = the first j maximising maps[j] + 2 * covered[j] (float32):
    adding 2 to covered maps ranks every covering image above every other.
    Row by row over one-dimensional views, with arithmetic and selects only
    (covered as 0/1 bytes), so that it vectorises."""
    n, h, w = maps.shape
    two = np.float32(2.0)
    best = np.empty(w, np.float32)
    found = np.empty(w, np.int32)
    for v in range(h):
        first, first_covered = maps[0, v], covered[0, v]
        for u in range(w):
            best[u] = first[u] + two * np.float32(first_covered[u])
            found[u] = 0
        for j in range(1, n):
            row, row_covered = maps[j, v], covered[j, v]
            for u in range(w):
                score = row[u] + two * np.float32(row_covered[u])
                higher = score > best[u]
                best[u] = score if higher else best[u]
                found[u] = j if higher else found[u]
        out = index[v]
        for u in range(w):
            out[u] = found[u]


def compose_mosaic(images: np.ndarray, index: np.ndarray) -> np.ndarray:
    """M[u, v] = images[index[u, v], u, v] (paper Eq. 5).

    images: (n, H, W, C); index: (H, W) int in [0, n). Returns (H, W, C).
    """
    return np.take_along_axis(images, index[None, :, :, None], axis=0)[0]


def align_pose(pose: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """(..., 14, 2) px of pool poses under (..., 2, 3) similarities (one per pose)."""
    transform = np.asarray(transform, np.float64)
    return np.asarray(pose, np.float64) @ np.swapaxes(transform[..., :2], -1, -2) + transform[..., None, :, 2]
