"""2D sources: real images with 2D joint annotations, mapped to LSP-14.

(Stub of the shared types; the loaders are being written.)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Pool:
    """The annotated 2D pool Q that the matcher searches (Eq. 3).

    poses: (N, 14, 2) float32 px, in the frame of the entry's (possibly
        mirrored) image.
    visible: (N, 14) bool; False for occluded or unannotated joints.
    image_index: (N,) int, index into ``images``; a mirrored entry shares the
        decoded image of its original.
    mirrored: (N,) bool; True when the entry is the left/right mirror of its
        image (its pixels are ``images[image_index][:, ::-1]``).
    images: decoded BGR uint8 images (H, W, 3), one per distinct file.
    ids: (N,) entry ids such as ``"lspet/im00001"`` or ``"lspet/im00001#m"``.
    stats: counts reported by the loaders (found, skipped, filtered, ...).
    """

    poses: np.ndarray
    visible: np.ndarray
    image_index: np.ndarray
    mirrored: np.ndarray
    images: list[np.ndarray]
    ids: list[str]
    stats: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.ids)
