"""How the inference service decodes an upload: its limits, a reduced-size JPEG decode, EXIF orientation.

- the header's width x height is checked before any pixel is decoded:
  ``INFER_MAX_PIXELS`` for any upload, ``INFER_MAX_PNG_PIXELS`` for a PNG (a
  PNG cannot be decoded at reduced size, so every one of its pixels costs);
- a JPEG larger than needed is decoded at 1/2, 1/4 or 1/8 of its size (the
  DCT scaling of libjpeg), the largest reduction that keeps its longer side
  at least ``INFER_DECODE_SIDE`` px: the letterbox crop is 220 px, so a
  12 MP photo costs what a 1 MP one does;
- the EXIF Orientation of a JPEG is applied, as browsers and imaging
  libraries do: the image and every 2D answer are in the display frame (the
  oriented image), whose size is ``image_size``.

Points found in the decoded image map to the display frame of the full-size
upload by ``to_full_frame`` (pixel centres at integers).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.errors import ImageDecodeError
from shared.imaging import check_image_type, decode_image, read_image_size
from shared.orientation import jpeg_orientation, orient_image, oriented_size


@dataclass(frozen=True)
class Decoded:
    """An upload as decoded: image (h, w, 3) uint8 BGR in the display frame, maybe reduced;
    size (W, H): the display frame of the full-size upload, in px."""

    image: np.ndarray
    size: tuple[int, int]

    def to_full_frame(self, points: np.ndarray) -> np.ndarray:
        """(..., 2) px in ``image`` -> px in the full-size display frame."""
        h, w = self.image.shape[:2]
        if (w, h) == self.size:
            return np.asarray(points, np.float64)
        scale = np.array([self.size[0] / w, self.size[1] / h])
        return (np.asarray(points, np.float64) + 0.5) * scale - 0.5


def reduction(width: int, height: int, decode_side: int) -> int:
    """The largest r in (1, 2, 4, 8) with max(width, height) / r >= decode_side (1 when none)."""
    side = max(width, height)
    return next((r for r in (8, 4, 2) if side / r >= decode_side), 1)


def check_header(data: bytes, content_type: str | None, *, max_pixels: int, max_png_pixels: int,
                 min_side: int) -> tuple[str, int, int]:
    """(format, width, height) of an upload from its header, once its type, sides and pixel count pass the
    limits (ImageDecodeError otherwise). Decodes no pixel."""
    image_format = check_image_type(content_type, data)
    width, height = read_image_size(data, image_format)
    if width < min_side or height < min_side:
        raise ImageDecodeError(f"the image is {width}x{height} px; at least {min_side} px a side is needed",
                               reason="too_small", width=width, height=height, min_side=min_side)
    limit, what = (max_png_pixels, "the PNG limit") if image_format == "png" else (max_pixels, "the limit")
    limit = min(limit, max_pixels)
    if width * height > limit:
        raise ImageDecodeError(f"the image is {width}x{height} = {width * height} px, over {what} of {limit} px",
                               reason="too_many_pixels", width=width, height=height, max_pixels=limit)
    return image_format, width, height


def decode_upload(data: bytes, content_type: str | None, *, max_pixels: int, max_png_pixels: int,
                  min_side: int, decode_side: int) -> Decoded:
    """Validate and decode an upload under the service's limits (ImageDecodeError when refused)."""
    image_format, width, height = check_header(data, content_type, max_pixels=max_pixels,
                                               max_png_pixels=max_png_pixels, min_side=min_side)
    r = reduction(width, height, decode_side) if image_format == "jpeg" else 1
    image = decode_image(data, content_type, max_pixels=max_pixels, min_side=min_side, reduce=r)
    orientation = jpeg_orientation(data) if image_format == "jpeg" else 1
    return Decoded(orient_image(image, orientation), oriented_size(width, height, orientation))


def decoded_pixels(data: bytes, content_type: str | None, *, max_pixels: int, max_png_pixels: int,
                   min_side: int, decode_side: int) -> int:
    """How many pixels decoding ``data`` will produce, from its header only; an upload over the limits
    raises ImageDecodeError here, before it holds any of the decode budget."""
    image_format, width, height = check_header(data, content_type, max_pixels=max_pixels,
                                               max_png_pixels=max_png_pixels, min_side=min_side)
    r = reduction(width, height, decode_side) if image_format == "jpeg" else 1
    return -(-width // r) * -(-height // r)
