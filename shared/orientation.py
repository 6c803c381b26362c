"""EXIF orientation of JPEG data: reading the tag and applying it, as browsers and imaging libraries do.

A camera stores the pixels in its sensor's grid and writes in the EXIF tag
Orientation (0x0112, values 1..8) how to turn them for display. The display
frame is the stored grid transformed as follows (TIFF 6.0 / EXIF 2.3):

=====  =====================================  =================
value  stored grid -> display                 display size
=====  =====================================  =================
1      as stored                              W x H
2      mirrored left-right                    W x H
3      rotated 180                            W x H
4      mirrored top-bottom                    W x H
5      transposed (mirror about the diagonal) H x W
6      rotated 90 clockwise                   H x W
7      transverse (mirror about the anti-diagonal) H x W
8      rotated 90 counter-clockwise           H x W
=====  =====================================  =================

A missing or unreadable tag means 1. Pure functions on bytes and arrays.
"""

from __future__ import annotations

import cv2
import numpy as np

from shared.errors import ImageDecodeError
from shared.imaging import jpeg_segments

ORIENTATION_TAG = 0x0112
#: The APP1 marker, the EXIF block's segment.
_APP1 = 0xE1


def jpeg_orientation(data: bytes) -> int:
    """The EXIF Orientation (1..8) of JPEG data, 1 when absent or malformed. Reads only the header."""
    try:
        for marker, i, length in jpeg_segments(data):
            if marker == _APP1 and data[i + 4:i + 10] == b"Exif\0\0":
                return _tiff_orientation(data[i + 10:i + 2 + length])
    except ImageDecodeError:
        pass
    return 1


def _tiff_orientation(tiff: bytes) -> int:
    """Orientation from the first IFD of a TIFF block (the EXIF payload), 1 when absent."""
    if len(tiff) < 8 or tiff[:2] not in (b"II", b"MM"):
        return 1
    order = "little" if tiff[:2] == b"II" else "big"
    ifd = int.from_bytes(tiff[4:8], order)
    if ifd + 2 > len(tiff):
        return 1
    count = int.from_bytes(tiff[ifd:ifd + 2], order)
    for k in range(count):
        entry = tiff[ifd + 2 + 12 * k:ifd + 14 + 12 * k]
        if len(entry) < 12:
            break
        if int.from_bytes(entry[:2], order) == ORIENTATION_TAG:
            value = int.from_bytes(entry[8:10], order)
            return value if 1 <= value <= 8 else 1
    return 1


def oriented_size(width: int, height: int, orientation: int) -> tuple[int, int]:
    """(width, height) of the display frame of a W x H stored grid."""
    return (height, width) if orientation >= 5 else (width, height)


def orient_image(image: np.ndarray, orientation: int) -> np.ndarray:
    """The (H, W, ...) stored grid turned into the display frame of ``orientation`` (1..8)."""
    ops = {
        1: lambda a: a,
        2: lambda a: cv2.flip(a, 1),
        3: lambda a: cv2.rotate(a, cv2.ROTATE_180),
        4: lambda a: cv2.flip(a, 0),
        5: lambda a: cv2.transpose(a),
        6: lambda a: cv2.rotate(a, cv2.ROTATE_90_CLOCKWISE),
        7: lambda a: cv2.rotate(cv2.transpose(a), cv2.ROTATE_180),
        8: lambda a: cv2.rotate(a, cv2.ROTATE_90_COUNTERCLOCKWISE),
    }
    return np.ascontiguousarray(ops.get(orientation, ops[1])(image))
