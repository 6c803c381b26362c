"""The network's 220 crops of annotated pool entries, boxed by their ground-truth 2D pose.

The box is the DESIGN normalisation box of the annotation
(``shared.camera.normalisation_box``), so the crop is the box the model was
trained on and the ground truth maps into the same 220 frame as a prediction.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from shared.camera import CROP_SIZE, apply_affine, box_to_crop_affine, crop_to_box, normalisation_box
from shared.errors import InvalidInputError
from shared.skeleton import NUM_JOINTS
from shared.sources import Pool, pool_image


def crop_pool_entry(pool: Pool, i: int) -> tuple[np.ndarray, np.ndarray]:
    """The 220 crop of one pool entry and its ground truth in the crop frame.

    Returns (crop (220, 220, 3) uint8 BGR, pose_2d (14, 2) px in the crop).
    Raises InvalidInputError when the entry has fewer than 2 visible joints.
    """
    image = np.ascontiguousarray(pool_image(pool, i))
    box = normalisation_box(pool.poses[i], pool.visible[i])
    return crop_to_box(image, *box), apply_affine(pool.poses[i], box_to_crop_affine(*box)).astype(np.float32)


def crop_pool_entries(pool: Pool, entries: Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The network inputs and ground truth of pool entries (``crop_pool_entry``), skipping those it refuses.

    Returns (images (N, 3, 220, 220) float32 RGB 0..255, pose_2d (N, 14, 2) px in
    the crops, visible (N, 14) bool, the number of entries skipped for too few
    visible joints); N = len(entries) - skipped.
    """
    crops, gts, vis = [], [], []
    for i in entries:
        try:
            crop, gt = crop_pool_entry(pool, i)
        except InvalidInputError:
            continue
        crops.append(crop[:, :, ::-1].transpose(2, 0, 1))
        gts.append(gt)
        vis.append(pool.visible[i])
    if not crops:
        return (np.zeros((0, 3, CROP_SIZE, CROP_SIZE), np.float32), np.zeros((0, NUM_JOINTS, 2), np.float32),
                np.zeros((0, NUM_JOINTS), bool), len(entries))
    return np.stack(crops).astype(np.float32), np.stack(gts), np.stack(vis), len(entries) - len(crops)
