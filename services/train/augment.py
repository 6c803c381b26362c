"""The training augmentation of one sample: flip, camera roll, zoom and shift, colour gain, erasing.

Augmentation (training only), drawn per sample from (seed, epoch,
sample id) so it does not depend on the worker layout: a horizontal flip
that mirrors the image, the 2D pose (u -> width - 1 - u, as
``shared.sources`` mirrors pool images) and the 3D pose (x -> -x in the
camera frame) and swaps left and right (``skeleton.mirror_pose_3d``); then the
class is re-assigned from the flipped 3D pose. Then a camera roll
(``camera.roll_view``: the image turns, the box is re-normalised, the 3D
pose turns about the optical axis, and the class is re-assigned; the image
border is reflected): with probability ``roll_prob`` uniform over the full
circle, else a tilt uniform in +-``tilt_deg``. The paper's views have no
roll; real photos do (tilted cameras, people upside down in flips and
falls). Then a mild zoom about the image centre and, when ``shift_jitter``
is set, a shift of the content by up to that share of the side along each
axis (the person is rarely centred in a user's crop; 2D labels follow; the
3D pose, being torso-centred and in mm, does not change), and a per-channel
colour gain. Last, when ``erase_prob`` is set, with that probability a
random rectangle of the image (``ERASE_AREA`` of its area, aspect ratio
within ``ERASE_ASPECT``) is filled with uniform noise, the labels kept: an
occluder over part of the person (random erasing, Zhong et al. 2017).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from shared.camera import apply_affine, roll_view, zoom_affine
from shared.skeleton import mirror_pose_3d
from shared.sources import mirror_pose, mirror_visible


@dataclass(frozen=True)
class Augment:
    """Label-preserving augmentation strengths (0 disables each)."""

    flip_prob: float = 0.5
    colour_jitter: float = 0.2
    scale_jitter: float = 0.1
    roll_prob: float = 0.0
    tilt_deg: float = 0.0
    shift_jitter: float = 0.0
    erase_prob: float = 0.0


NO_AUGMENT = Augment(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


#: Random erasing: the rectangle's share of the image area, and its width / height, drawn log-uniform.
ERASE_AREA = (0.02, 0.2)


ERASE_ASPECT = (0.3, 1 / 0.3)

#: ``disguise_photo``: the range of each channel's gain, its largest offset (0..255 levels), the blur's
#: sigma (px) and the resampling factor.
DISGUISE_GAIN = (0.7, 1.3)
DISGUISE_OFFSET = 25.0
DISGUISE_BLUR_PX = 1.2
DISGUISE_DOWNSAMPLE = 2


def draw_rolls(aug: Augment, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Roll angles in degrees: uniform in +-180 with probability roll_prob, else uniform in +-tilt_deg."""
    rolled = rng.random(n) < aug.roll_prob
    return np.where(rolled, rng.uniform(-180.0, 180.0, n), rng.uniform(-aug.tilt_deg, aug.tilt_deg, n))


def mirror_sample(image: np.ndarray, pose_2d: np.ndarray, pose_3d: np.ndarray, visible: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The left/right mirror of a sample.

    image: (H, W, 3); pose_2d: (14, 2) px in that image (u -> W - 1 - u, as
    ``sources.mirror_pose``); pose_3d: (14, 3) mm camera frame (x -> -x);
    visible: (14,). Joint labels swap sides (a mirrored right wrist is a left
    wrist). Mirroring twice gives the sample back.
    """
    return (np.ascontiguousarray(image[:, ::-1]), mirror_pose(pose_2d, image.shape[1]), mirror_pose_3d(pose_3d),
            mirror_visible(visible))


def roll_sample(image: np.ndarray, pose_2d: np.ndarray, pose_3d: np.ndarray, roll_deg: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roll the camera of a (H, W, 3) sample by ``roll_deg`` (``camera.roll_view``).

    pose_2d (14, 2) px and pose_3d (14, 3) mm follow; the border is reflected.
    """
    pose_2d, pose_3d, affine = roll_view(pose_2d, pose_3d, roll_deg, size=image.shape[0])
    out = cv2.warpAffine(image, affine, image.shape[1::-1], flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT_101)
    return out, pose_2d.astype(np.float32), pose_3d.astype(np.float32)


def zoom_sample(image: np.ndarray, pose_2d: np.ndarray, scale: float, shift: tuple[float, float] = (0.0, 0.0)
                ) -> tuple[np.ndarray, np.ndarray]:
    """Zoom an (H, W, 3) image by ``scale`` about its centre, then move its content by ``shift`` (dx, dy) px;
    (14, 2) px follows. The border is black."""
    h, w = image.shape[:2]
    affine = zoom_affine(w, h, scale, *shift)
    out = cv2.warpAffine(image, affine, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0)
    return out, apply_affine(pose_2d, affine).astype(np.float32)


def jitter_colour(image: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """Multiply each channel of an (H, W, 3) uint8 image by ``gains`` (3,), saturating."""
    return np.clip(image.astype(np.float32) * gains.astype(np.float32), 0, 255).astype(np.uint8)


def disguise_photo(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A source photo made unlike itself: (H, W, 3) uint8 -> (H, W, 3) uint8.

    Each channel is scaled by a gain in ``DISGUISE_GAIN`` and shifted by up to
    ``DISGUISE_OFFSET`` (uniform), the channels are shuffled, the image is
    blurred (Gaussian, sigma ``DISGUISE_BLUR_PX``) and resampled down by
    ``DISGUISE_DOWNSAMPLE`` and back (area, then bilinear); it saturates once,
    at the end. A network errs in 2D on images pasted from such photos about as
    on images pasted from photos it never saw (docs/lifting.md, which also
    shows that a lifting network trained on such material does worse).
    """
    h, w = image.shape[:2]
    out = image.astype(np.float32) * rng.uniform(*DISGUISE_GAIN, 3).astype(np.float32)
    out = (out + rng.uniform(-DISGUISE_OFFSET, DISGUISE_OFFSET, 3).astype(np.float32))[..., rng.permutation(3)]
    out = cv2.GaussianBlur(out, (0, 0), DISGUISE_BLUR_PX)
    small = (max(8, w // DISGUISE_DOWNSAMPLE), max(8, h // DISGUISE_DOWNSAMPLE))
    out = cv2.resize(cv2.resize(out, small, interpolation=cv2.INTER_AREA), (w, h))
    return np.clip(out, 0, 255).astype(np.uint8)


def erase_rectangle(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A copy of an (H, W, 3) uint8 image with one random rectangle filled with uniform noise 0..255.

    The rectangle covers ``ERASE_AREA`` of the image (uniform) with a width /
    height ratio in ``ERASE_ASPECT`` (log-uniform), clipped to the image, at a
    uniform position where it fits.
    """
    h, w = image.shape[:2]
    area = rng.uniform(*ERASE_AREA) * h * w
    aspect = np.exp(rng.uniform(*np.log(ERASE_ASPECT)))
    eh = int(np.clip(round(np.sqrt(area / aspect)), 1, h))
    ew = int(np.clip(round(np.sqrt(area * aspect)), 1, w))
    top, left = int(rng.integers(0, h - eh + 1)), int(rng.integers(0, w - ew + 1))
    out = image.copy()
    out[top:top + eh, left:left + ew] = rng.integers(0, 256, (eh, ew, image.shape[2]), dtype=np.uint8)
    return out


def augment_sample(image: np.ndarray, pose_2d: np.ndarray, pose_3d: np.ndarray, visible: np.ndarray,
                   aug: Augment, rng: np.random.Generator
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
    """Draw one augmentation; returns (image, pose_2d, pose_3d, visible, flipped)."""
    flipped = bool(rng.random() < aug.flip_prob)
    if flipped:
        image, pose_2d, pose_3d, visible = mirror_sample(image, pose_2d, pose_3d, visible)
    if aug.roll_prob > 0 or aug.tilt_deg > 0:
        roll = float(draw_rolls(aug, rng))
        if roll != 0.0:
            image, pose_2d, pose_3d = roll_sample(image, pose_2d, pose_3d, roll)
    if aug.scale_jitter > 0 or aug.shift_jitter > 0:
        # Each draw only when asked for: runs without a shift keep their random streams.
        scale = float(rng.uniform(1 - aug.scale_jitter, 1 + aug.scale_jitter)) if aug.scale_jitter > 0 else 1.0
        dx, dy = (rng.uniform(-aug.shift_jitter, aug.shift_jitter, 2) * image.shape[1::-1]
                  if aug.shift_jitter > 0 else (0.0, 0.0))
        image, pose_2d = zoom_sample(image, pose_2d, scale, (float(dx), float(dy)))
    if aug.colour_jitter > 0:
        image = jitter_colour(image, rng.uniform(1 - aug.colour_jitter, 1 + aug.colour_jitter, 3))
    if aug.erase_prob > 0 and rng.random() < aug.erase_prob:  # drawn last: runs without it keep their streams
        image = erase_rectangle(image, rng)
    return image, pose_2d, pose_3d, visible, flipped
