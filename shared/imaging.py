"""Uploaded image bytes: type rule, header dimensions, decoding and the letterbox.

Pure functions on bytes and arrays. Every refusal raises
``shared.errors.ImageDecodeError`` with a ``reason`` field, one of
``REASONS``, so that a service can map it to a status without parsing
messages: ``unsupported_type`` means "not an image type we accept" (HTTP
415); every other reason means the bytes claim to be JPEG or PNG but cannot
be used (HTTP 422).

The type rule (``check_image_type``), given the declared type of the upload
(the multipart part's Content-Type) and the first bytes of the data:

1. The declared type must be a JPEG or PNG type (``image/jpeg``,
   ``image/jpg``, ``image/pjpeg``, ``image/png``, ``image/x-png``) or say
   nothing (absent or ``application/octet-stream``); any other declared
   type is ``unsupported_type``.
2. The magic bytes decide the format: JPEG (``FF D8 FF``) or PNG (the 8-byte
   signature) is accepted, even if the declared type names the other one
   (clients mislabel, the bytes do not lie).
3. Magic bytes of another image format (GIF, BMP, TIFF, WebP, AVIF/HEIF) are
   ``unsupported_type``.
4. Unknown magic bytes are ``unsupported_type`` when nothing declared an
   image, and ``undecodable`` when the declared type claimed JPEG or PNG.

Decompression bombs: the dimensions are read from the PNG IHDR chunk or the
JPEG SOF segment and checked against the pixel limit before any pixel is
decoded. Truncation: a JPEG must hold an EOI marker after its frame header
(entropy-coded data cannot contain ``FF D9``), and a sequential one must code
every block of its frame (``shared.jpeg_scan``: a file cut short and given an
EOI again decodes without error, on flat grey); a PNG must hold an IEND
chunk; both must decode.

EXIF orientation is not applied here: the pixel frame is the stored pixel
grid, the one the header describes (training annotations index it). The
inference service turns uploads into their display frame itself
(``shared.orientation``).

The letterbox (docs/design.md, "The REST contracts"): the image is treated as the
normalisation box, so the crop is the square of side ``max(w, h) * pad``
centred on ``(w / 2, h / 2)``, resized to 220 with black outside the image.
That centre makes a 220x220 image with pad 1 map to the crop by the identity
(no resampling). Points move between the frames by the same affine that
warps the pixels (``shared.camera.box_to_crop_affine``, the rule training
crops use), so 2D answers are in the uploaded image's pixel coordinates, with
cv2's convention of pixel centres at integer coordinates.
"""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import numpy as np

from shared.camera import CROP_SIZE, apply_affine, box_to_crop_affine, crop_to_box
from shared.errors import ImageDecodeError
from shared.jpeg_scan import EOI, SOF_MARKERS, SOS, STANDALONE_MARKERS, scan_completeness

REASONS = ("unsupported_type", "empty", "undecodable", "truncated", "too_small", "too_many_pixels")

JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: Declared types naming an accepted format, and those that name none.
DECLARED_TYPES = {"image/jpeg": "jpeg", "image/jpg": "jpeg", "image/pjpeg": "jpeg",
                  "image/png": "png", "image/x-png": "png"}
GENERIC_TYPES = ("", "application/octet-stream")
#: Magic bytes of image formats that are recognised only to be refused.
_OTHER_MAGIC = ((b"GIF87a", "gif"), (b"GIF89a", "gif"), (b"BM", "bmp"), (b"II*\x00", "tiff"),
                (b"MM\x00*", "tiff"))


def sniff_image_format(data: bytes) -> str | None:
    """The image format named by the magic bytes of data, or None.

    Returns "jpeg", "png", or the name of a recognised but unaccepted format
    ("gif", "bmp", "tiff", "webp", "heif").
    """
    if data.startswith(JPEG_MAGIC):
        return "jpeg"
    if data.startswith(PNG_MAGIC):
        return "png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    if data[4:8] == b"ftyp" and data[8:12] in (b"avif", b"avis", b"heic", b"heix", b"mif1", b"msf1"):
        return "heif"
    for magic, name in _OTHER_MAGIC:
        if data.startswith(magic):
            return name
    return None


def check_image_type(declared_type: str | None, data: bytes) -> str:
    """Apply the module's type rule; return the accepted format, "jpeg" or "png".

    declared_type: the upload's Content-Type (parameters are ignored) or None.
    Raises ImageDecodeError (reason "empty", "unsupported_type" or "undecodable").
    """
    declared = (declared_type or "").split(";", 1)[0].strip().lower()
    if declared not in DECLARED_TYPES and declared not in GENERIC_TYPES:
        raise ImageDecodeError(f"content type {declared!r} is not an accepted image type; "
                               "send image/jpeg or image/png", reason="unsupported_type",
                               content_type=declared)
    if not data:
        raise ImageDecodeError("the image is empty (0 bytes)", reason="empty")
    sniffed = sniff_image_format(data)
    if sniffed in ("jpeg", "png"):
        return sniffed
    if sniffed is not None:
        raise ImageDecodeError(f"{sniffed.upper()} images are not accepted; send JPEG or PNG",
                               reason="unsupported_type", content_type=declared, sniffed=sniffed)
    if declared in DECLARED_TYPES:
        raise ImageDecodeError(f"the data is declared {declared} but does not start like a "
                               f"{DECLARED_TYPES[declared].upper()} file", reason="undecodable",
                               content_type=declared)
    raise ImageDecodeError("the data is not a JPEG or PNG image (unknown magic bytes)",
                           reason="unsupported_type", content_type=declared)


def read_image_size(data: bytes, image_format: str) -> tuple[int, int]:
    """(width, height) in px from the header of JPEG or PNG data, decoding no pixel.

    Raises ImageDecodeError (reason "truncated" or "undecodable").
    """
    if image_format == "png":
        return _png_size(data)
    if image_format == "jpeg":
        return _jpeg_frame(data)[:2]
    raise ValueError(f"unknown image format {image_format!r}")


def _png_size(data: bytes) -> tuple[int, int]:
    # Signature (8) + chunk length (4) + "IHDR" (4) + width (4) + height (4).
    if len(data) < 24:
        raise ImageDecodeError(f"PNG ends after {len(data)} bytes, inside its header", reason="truncated")
    if data[12:16] != b"IHDR":
        raise ImageDecodeError("PNG does not start with an IHDR chunk", reason="undecodable")
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def jpeg_segments(data: bytes) -> Iterator[tuple[int, int, int]]:
    """(marker, offset of its 0xFF byte, length field) of each segment of JPEG data up to its scan.

    The walk ends with the start-of-scan or end-of-image marker (yielded with
    length 0) or where the data runs out. Raises ImageDecodeError (reason
    "undecodable") where a marker is expected and absent, or a segment's
    length is under 2.
    """
    i, n = 2, len(data)
    while i + 1 < n:
        if data[i] != 0xFF:
            raise ImageDecodeError(f"JPEG marker expected at byte {i}", reason="undecodable")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte before a marker
            i += 1
            continue
        if marker in STANDALONE_MARKERS:
            i += 2
            continue
        if marker in (EOI, SOS):
            yield marker, i, 0
            return
        if i + 4 > n:
            return
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if length < 2:
            raise ImageDecodeError(f"JPEG segment at byte {i} has length {length}", reason="undecodable")
        yield marker, i, length
        i += 2 + length


def _jpeg_frame(data: bytes) -> tuple[int, int, int]:
    """(width, height, offset of the SOF marker) of JPEG data."""
    for marker, i, _ in jpeg_segments(data):
        if marker in (EOI, SOS):
            raise ImageDecodeError("JPEG has no frame header before its scan", reason="undecodable")
        if marker in SOF_MARKERS:
            if i + 9 > len(data):
                break
            height = int.from_bytes(data[i + 5:i + 7], "big")
            width = int.from_bytes(data[i + 7:i + 9], "big")
            if height == 0:
                raise ImageDecodeError("JPEG height defined later by DNL is not supported",
                                       reason="undecodable")
            return width, height, i
    raise ImageDecodeError(f"JPEG ends after {len(data)} bytes, before its frame header", reason="truncated")


#: cv2 flags decoding a JPEG at 1/r of its size in each axis (libjpeg's DCT scaling): r -> flag.
_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}


def decode_image(data: bytes, declared_type: str | None = None, *, max_pixels: int,
                 min_side: int = 8, reduce: int = 1) -> np.ndarray:
    """Validate and decode uploaded JPEG or PNG bytes to a BGR image.

    declared_type: the upload's Content-Type, or None (see the type rule).
    max_pixels: the largest accepted width * height, checked on the header
    before decoding. min_side: the smallest accepted width and height (px).
    reduce: 1, 2, 4 or 8; a JPEG is decoded at ceil(W / reduce) x
    ceil(H / reduce) px, at a fraction of the time and memory (a PNG always
    at full size). Returns (H, W, 3) uint8 BGR in the stored pixel grid.
    Raises ImageDecodeError with a reason.
    """
    image_format = check_image_type(declared_type, data)
    if image_format == "jpeg":
        width, height, sof_offset = _jpeg_frame(data)
    else:
        width, height = _png_size(data)
    if width < min_side or height < min_side:
        raise ImageDecodeError(f"the image is {width}x{height} px; at least {min_side} px a side is needed",
                               reason="too_small", width=width, height=height, min_side=min_side)
    if width * height > max_pixels:
        raise ImageDecodeError(f"the image is {width}x{height} = {width * height} px, over the limit "
                               f"of {max_pixels} px", reason="too_many_pixels", width=width,
                               height=height, max_pixels=max_pixels)
    if image_format == "jpeg" and data.rfind(b"\xff\xd9", sof_offset) < 0:
        raise ImageDecodeError("JPEG is truncated (no end-of-image marker)", reason="truncated")
    if image_format == "jpeg" and (blocks := scan_completeness(data)) is not None and blocks[0] < blocks[1]:
        raise ImageDecodeError(f"JPEG is truncated: its data codes {blocks[0]} of the {blocks[1]} MCUs "
                               "its header promises", reason="truncated")
    if image_format == "png" and data.rfind(b"IEND", 33) < 0:
        raise ImageDecodeError("PNG is truncated (no IEND chunk)", reason="truncated")
    reduce = reduce if image_format == "jpeg" else 1
    image = cv2.imdecode(np.frombuffer(data, np.uint8), _REDUCED[reduce] | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None:
        raise ImageDecodeError(f"the {image_format.upper()} data cannot be decoded (corrupt or truncated)",
                               reason="undecodable")
    if image.shape[:2] != (-(-height // reduce), -(-width // reduce)):
        raise ImageDecodeError(f"decoded {image.shape[1]}x{image.shape[0]} px but the header says "
                               f"{width}x{height}", reason="undecodable")
    return image


def letterbox_affine(width: int, height: int, pad: float = 1.0, size: int = CROP_SIZE) -> np.ndarray:
    """(2, 3) affine taking image px to letterbox crop px (see module doc).

    The square box has side max(width, height) * pad and is centred on
    (width / 2, height / 2); the crop is size x size.
    """
    if pad < 1.0 or not np.isfinite(pad):
        raise ValueError(f"pad must be a finite number >= 1, got {pad}")
    return box_to_crop_affine(width / 2.0, height / 2.0, max(width, height) * pad, size)


def letterbox_image(image: np.ndarray, pad: float = 1.0, size: int = CROP_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """Letterbox an (H, W, C) image into a size x size crop, black outside it.

    Returns (crop (size, size, C) of the image's dtype, affine (2, 3) image px
    -> crop px).
    """
    height, width = image.shape[:2]
    affine = letterbox_affine(width, height, pad, size)
    crop = crop_to_box(image, width / 2.0, height / 2.0, max(width, height) * pad, size)
    return crop, affine


def crop_points_to_image(points: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """Map (..., 2) crop px back to image px through the inverse of a (2, 3) image->crop affine."""
    inverse = cv2.invertAffineTransform(np.asarray(affine, np.float64))
    return apply_affine(np.asarray(points, np.float64), inverse)
