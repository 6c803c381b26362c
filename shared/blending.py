"""Pose-aware blending (paper section 2.2).

Each pixel (u, v) takes the normalised histogram of the index map over a
square window R(u, v) as weights, ``w_j[u, v] = Hist(index(R(u, v)))``, and the
output is ``M[u, v] = sum_j w_j[u, v] I'_j[u, v]``. The window is small on the
body, so that the body keeps its detail, and grows away from it, so that
background seams fade out.

Window law (the paper gives none): the half-size is
``r = clip(round(R_MIN_PX + R_SLOPE * dist), R_MIN_PX, R_MAX_PX)`` where dist is
the Euclidean distance (px) from (u, v) to the query skeleton, drawn with
``skeleton.LIMBS`` as 1-px lines in the frame (``skeleton_distance``). The
window is (2r + 1) px square, clipped to the image at its borders, and the
histogram counts only the pixels inside the image. On the skeleton r = 2: a
seam across a limb fades over 5 px, which keeps the limb's edges; the window
then grows by 0.6 px per px of distance and reaches r = 24 (a 49 px window,
a third of the body's height) 37 px away from the skeleton, where seams
between backgrounds are long straight cuts that need the wide fade.

Cost: one integral image per index value present (cv2.integral) and four
look-ups per pixel and value, O(n * H * W). ``blend_weights`` does it with
numpy; ``blend_images`` fuses the look-ups with the weighted sum in a compiled
(numba) pass, several times faster than numpy's temporaries.
"""

from __future__ import annotations

import cv2
import numba
import numpy as np

from shared.camera import CROP_SIZE
from shared.skeleton import LIMBS

R_MIN_PX = 2
R_SLOPE = 0.6
R_MAX_PX = 24


def skeleton_distance(pose_2d: np.ndarray, size: int = CROP_SIZE) -> np.ndarray:
    """(size, size) float32 distance (px) of each pixel to the drawn skeleton.

    pose_2d: (14, 2) px in the size x size frame.
    """
    canvas = np.ones((size, size), np.uint8)
    pts = np.round(np.asarray(pose_2d, np.float64) * 16).astype(np.int32)
    for a, b in LIMBS:
        cv2.line(canvas, tuple(int(c) for c in pts[a]), tuple(int(c) for c in pts[b]), 0, 1, cv2.LINE_8, 4)
    return cv2.distanceTransform(canvas, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def window_radius(distance: np.ndarray, r_min: int = R_MIN_PX, slope: float = R_SLOPE,
                  r_max: int = R_MAX_PX) -> np.ndarray:
    """Half-size (int32 px) of R(u, v) from the distance to the skeleton (module doc)."""
    return np.clip(np.rint(r_min + slope * np.asarray(distance)), r_min, r_max).astype(np.int32)


def window_support(mask: np.ndarray, margin: int) -> tuple[int, int, int, int] | None:
    """The box of pixels whose window (half-size <= margin) can meet ``mask``.

    mask: (H, W) bool. Returns (x0, y0, x1, y1) for the slice [y0:y1, x0:x1]:
    the bounding box of mask grown by margin and clipped to the image; None
    when mask is empty. Blending reads image j only inside the support of
    ``index == j``.
    """
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return None
    h, w = mask.shape
    return (max(int(cols[0]) - margin, 0), max(int(rows[0]) - margin, 0),
            min(int(cols[-1]) + margin + 1, w), min(int(rows[-1]) + margin + 1, h))


def window_supports(index: np.ndarray, num_labels: int, margin: int) -> list[tuple[int, int, int, int] | None]:
    """``window_support(index == j, margin)`` for every label j < num_labels,
    from one compiled pass over the index map (H, W) int."""
    boxes = np.empty((num_labels, 4), np.int64)
    _label_boxes(np.ascontiguousarray(index, np.int64), boxes)
    h, w = index.shape
    return [None if x1 < 0 else (max(x0 - margin, 0), max(y0 - margin, 0), min(x1 + margin + 1, w),
                                 min(y1 + margin + 1, h)) for x0, y0, x1, y1 in boxes.tolist()]


@numba.njit(cache=True, nogil=True)
def _label_boxes(index, boxes):  # pragma: no cover - compiled
    """boxes[j] = (first column, first row, last column, last row) of label j; -1s when absent."""
    h, w = index.shape
    boxes[:, 0], boxes[:, 1] = w, h
    boxes[:, 2], boxes[:, 3] = -1, -1
    for v in range(h):
        for u in range(w):
            j = index[v, u]
            boxes[j, 0] = min(boxes[j, 0], u)
            boxes[j, 1] = min(boxes[j, 1], v)
            boxes[j, 2] = max(boxes[j, 2], u)
            boxes[j, 3] = max(boxes[j, 3], v)


def _window_corners(radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices into an (H+1, W+1) integral image of the four corners of
    every pixel's clipped window, and the windows' areas.

    Returns (corners (4, H*W) int64 for the terms + - - +, area (H*W,) int64).
    """
    h, w = radius.shape
    vs, us = np.mgrid[0:h, 0:w]
    y0 = np.clip(vs - radius, 0, h - 1).ravel()
    y1 = np.clip(vs + radius, 0, h - 1).ravel() + 1
    x0 = np.clip(us - radius, 0, w - 1).ravel()
    x1 = np.clip(us + radius, 0, w - 1).ravel() + 1
    stride = w + 1
    corners = np.stack([y1 * stride + x1, y0 * stride + x1, y1 * stride + x0, y0 * stride + x0])
    return corners, (y1 - y0) * (x1 - x0)


def window_counts(index: np.ndarray, radius: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Histogram of index values over every pixel's window, by integral images.

    index: (H, W) int; radius: (H, W) int >= 0 half-sizes; labels: (L,) the
    index values to count. Returns (counts (H*W, L) int32, area (H*W,) int64:
    the number of window pixels inside the image).
    """
    corners, area = _window_corners(radius)
    onehot = np.equal(index[..., None], np.asarray(labels)).view(np.uint8)  # (H, W, L)
    integral = cv2.integral(onehot, sdepth=cv2.CV_32S).reshape(-1, len(labels))
    look = np.take(integral, corners, axis=0)  # (4, H*W, L); np.take is much faster than [] here
    return look[0] - look[1] - look[2] + look[3], area


def blend_weights(index: np.ndarray, radius: np.ndarray, num_images: int) -> np.ndarray:
    """w_j[u, v]: the share of pixels of R(u, v) whose index is j.

    index: (H, W) int in [0, num_images); radius: (H, W) int >= 0 half-sizes.
    Returns (num_images, H, W) float32, summing to 1 over j at every pixel.
    """
    h, w = index.shape
    counts, area = window_counts(index, radius, np.arange(num_images))
    return (counts / area[:, None]).astype(np.float32).T.reshape(num_images, h, w)


def blend_images_reference(images: np.ndarray, index: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """``blend_images`` by numpy: the weights of ``blend_weights`` times the
    images, summed over the index values, rounded half up. (n, H, W, C)
    uint8, (H, W) int, (H, W) int -> (H, W, C) uint8. Slow: for tests."""
    counts, area = window_counts(index, radius, np.arange(len(images)))
    total = np.einsum("hwn,nhwc->hwc", counts.reshape(*index.shape, -1).astype(np.float64),
                      images.astype(np.float64))
    return (total / area.reshape(index.shape)[..., None] + 0.5).astype(np.uint8)


def blend_images(images: np.ndarray, index: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """M[u, v] = sum_j w_j[u, v] images[j, u, v] with the window weights.

    images: (n, H, W, C) uint8; index: (H, W) int in [0, n); radius: (H, W)
    int. Only the images that the index uses are read. Returns (H, W, C)
    uint8, rounded half up.

    Same integral images as ``blend_weights`` (one per index value present,
    all built in one compiled pass over the index map), but the four look-ups
    per pixel and value and the weighted sum run fused in one compiled pass,
    without (H*W, n) temporaries; a window with one label only copies the
    pixel. The result is bit for bit ``blend_images_reference``.
    """
    n, h, w, c = images.shape
    index = np.ascontiguousarray(index, np.int64)
    present = np.flatnonzero(np.bincount(index.ravel(), minlength=n))
    slots = np.full(n, -1, np.int64)
    slots[present] = np.arange(len(present))
    integral = np.empty((h + 1, w + 1, len(present)), np.int32)
    _label_integral(index, slots, integral)
    out = np.empty((h, w, c), np.uint8)
    _blend_pass(integral, np.ascontiguousarray(radius, np.int32), images, index, slots, present, out)
    return out


@numba.njit(cache=True, nogil=True)
def _label_integral(index, slots, integral):  # pragma: no cover - compiled
    """integral[v, u, s] = number of pixels of index[:v, :u] equal to the
    label in slot s (slots: label -> slot): the integral images of the
    one-hot planes, all labels in one pass, as cv2.integral would give them."""
    h, w = index.shape
    row = np.zeros(integral.shape[2], np.int32)
    integral[0, :, :] = 0
    for v in range(h):
        row[:] = 0
        integral[v + 1, 0, :] = 0
        for u in range(w):
            row[slots[index[v, u]]] += 1
            for s in range(row.shape[0]):
                integral[v + 1, u + 1, s] = integral[v, u + 1, s] + row[s]


@numba.njit(cache=True, nogil=True)
def _blend_pass(integral, radius, images, index, slots, labels, out):  # pragma: no cover - compiled
    """out[v, u] = round(sum_s count_s(R(v, u)) * images[labels[s], v, u] / |R(v, u)|).

    A window that holds one label only (its count is the area) copies that
    image's pixel, which is what the sum gives: (area * x) / area = x exactly
    in float64, for integer x.
    """
    h, w, channels = out.shape
    num_labels = labels.shape[0]
    acc = np.zeros(channels, np.float64)
    for v in range(h):
        for u in range(w):
            r = radius[v, u]
            y0, y1 = max(v - r, 0), min(v + r, h - 1) + 1
            x0, x1 = max(u - r, 0), min(u + r, w - 1) + 1
            area = (y1 - y0) * (x1 - x0)
            own = slots[index[v, u]]
            if integral[y1, x1, own] - integral[y0, x1, own] - integral[y1, x0, own] + integral[y0, x0, own] == area:
                for ch in range(channels):
                    out[v, u, ch] = images[index[v, u], v, u, ch]
                continue
            acc[:] = 0.0
            for s in range(num_labels):
                count = integral[y1, x1, s] - integral[y0, x1, s] - integral[y1, x0, s] + integral[y0, x0, s]
                if count:
                    j = labels[s]
                    for ch in range(channels):
                        acc[ch] += count * images[j, v, u, ch]
            for ch in range(channels):
                out[v, u, ch] = np.uint8(acc[ch] / area + 0.5)
