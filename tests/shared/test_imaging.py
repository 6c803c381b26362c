"""shared.imaging: the type rule, header sizes, decoding refusals and the letterbox geometry."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from shared.camera import apply_affine
from shared.errors import ImageDecodeError
from shared.imaging import (
    check_image_type, crop_points_to_image, decode_image, letterbox_affine, letterbox_image,
    jpeg_segments, read_image_size, sniff_image_format,
)

LIMIT = 10_000_000


def textured(width: int, height: int, seed: int = 0) -> np.ndarray:
    """A (height, width, 3) uint8 BGR image with some structure."""
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.integers(0, 256, (height, width, 3), dtype=np.uint8), (5, 5), 0)


def encode(image: np.ndarray, ext: str, *params: int) -> bytes:
    ok, buf = cv2.imencode(ext, image, list(params))
    assert ok
    return buf.tobytes()


def png_header(width: int, height: int) -> bytes:
    """A PNG signature and IHDR chunk claiming width x height (8-bit RGB), nothing after it."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr
            + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr)))


def jpeg_header(width: int, height: int) -> bytes:
    """SOI, an APP0 segment, and a baseline SOF0 segment claiming width x height; no scan."""
    app0 = b"\xff\xe0" + struct.pack(">H", 16) + b"JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00"
    sof0 = b"\xff\xc0" + struct.pack(">HBHHB", 17, 8, height, width, 3) + b"\x01\x11\x00\x02\x11\x01\x03\x11\x01"
    return b"\xff\xd8" + app0 + sof0


def reason_of(excinfo: pytest.ExceptionInfo) -> str:
    return excinfo.value.fields["reason"]


# --- the type rule ------------------------------------------------------------------

@pytest.mark.parametrize(("data", "expected"), [
    (b"\xff\xd8\xff\xe0rest", "jpeg"), (b"\x89PNG\r\n\x1a\nrest", "png"), (b"GIF89a...", "gif"),
    (b"BM\x00\x00", "bmp"), (b"II*\x00", "tiff"), (b"RIFF\x00\x00\x00\x00WEBPVP8 ", "webp"),
    (b"\x00\x00\x00\x1cftypavif", "heif"), (b"hello", None), (b"", None),
])
def test_sniff_image_format_known_magic(data: bytes, expected: str | None) -> None:
    assert sniff_image_format(data) == expected


JPEG = b"\xff\xd8\xff\xe0 jpeg body"
PNG = b"\x89PNG\r\n\x1a\n png body"


@pytest.mark.parametrize(("declared", "data", "expected"), [
    ("image/jpeg", JPEG, "jpeg"), ("image/png", PNG, "png"), (None, JPEG, "jpeg"),
    ("application/octet-stream", PNG, "png"), ("IMAGE/PNG; charset=binary", PNG, "png"),
    ("image/jpg", JPEG, "jpeg"),
    ("image/png", JPEG, "jpeg"),  # mislabelled: the bytes decide
])
def test_check_image_type_accepts(declared: str | None, data: bytes, expected: str) -> None:
    assert check_image_type(declared, data) == expected


@pytest.mark.parametrize(("declared", "data", "reason"), [
    ("text/plain", JPEG, "unsupported_type"),      # declared type is not an image type
    ("image/gif", b"GIF89a", "unsupported_type"),   # an image type, but not accepted
    ("image/jpeg", b"GIF89a....", "unsupported_type"),  # the magic says GIF
    (None, b"just some text", "unsupported_type"),  # nothing says it is an image
    ("application/octet-stream", b"%PDF-1.4", "unsupported_type"),
    ("image/jpeg", b"not a jpeg at all", "undecodable"),  # claims JPEG, is not
    ("image/png", b"", "empty"),
    (None, b"", "empty"),
])
def test_check_image_type_refuses(declared: str | None, data: bytes, reason: str) -> None:
    with pytest.raises(ImageDecodeError) as excinfo:
        check_image_type(declared, data)
    assert reason_of(excinfo) == reason


# --- header sizes -------------------------------------------------------------------

@pytest.mark.parametrize(("ext", "params"), [
    (".png", ()), (".jpg", ()), (".jpg", (cv2.IMWRITE_JPEG_PROGRESSIVE, 1)),
])
def test_read_image_size_matches_encoder(ext: str, params: tuple) -> None:
    data = encode(textured(37, 23), ext, *params)
    fmt = sniff_image_format(data)
    assert read_image_size(data, fmt) == (37, 23)


def test_read_image_size_of_bare_headers() -> None:
    assert read_image_size(png_header(640, 480), "png") == (640, 480)
    assert read_image_size(jpeg_header(1920, 1080), "jpeg") == (1920, 1080)


def test_read_image_size_skips_fill_bytes_before_markers() -> None:
    data = jpeg_header(33, 44)
    padded = data[:2] + b"\xff\xff" + data[2:]
    assert read_image_size(padded, "jpeg") == (33, 44)


@pytest.mark.parametrize("cut", [10, 20])
def test_read_image_size_of_a_cut_header_is_truncated(cut: int) -> None:
    with pytest.raises(ImageDecodeError) as excinfo:
        read_image_size(jpeg_header(100, 100)[:cut], "jpeg")
    assert reason_of(excinfo) == "truncated"
    with pytest.raises(ImageDecodeError) as excinfo:
        read_image_size(png_header(100, 100)[:cut], "png")
    assert reason_of(excinfo) == "truncated"


# --- decoding -----------------------------------------------------------------------

def test_decode_image_png_round_trip_is_exact() -> None:
    image = textured(41, 29)
    decoded = decode_image(encode(image, ".png"), "image/png", max_pixels=LIMIT)
    np.testing.assert_array_equal(decoded, image)


def test_decode_image_jpeg_is_close_and_grey_becomes_bgr() -> None:
    image = cv2.resize(textured(8, 6), (64, 48), interpolation=cv2.INTER_CUBIC)  # smooth: JPEG keeps it
    decoded = decode_image(encode(image, ".jpg", cv2.IMWRITE_JPEG_QUALITY, 98), None, max_pixels=LIMIT)
    assert decoded.shape == (48, 64, 3) and decoded.dtype == np.uint8
    assert np.abs(decoded.astype(int) - image).mean() < 3.0
    grey = decode_image(encode(image[:, :, 0], ".png"), None, max_pixels=LIMIT)
    assert grey.shape == (48, 64, 3)
    np.testing.assert_array_equal(grey[:, :, 0], image[:, :, 0])


def test_decode_image_refuses_over_the_pixel_limit_from_the_header_alone() -> None:
    # Headers only: the refusal comes before any attempt to decode (which would fail).
    for data in (png_header(50_000, 50_000), jpeg_header(60_000, 60_000)):
        with pytest.raises(ImageDecodeError) as excinfo:
            decode_image(data, None, max_pixels=LIMIT)
        assert reason_of(excinfo) == "too_many_pixels"
    with pytest.raises(ImageDecodeError) as excinfo:
        decode_image(encode(textured(101, 100), ".png"), None, max_pixels=100 * 100)
    assert reason_of(excinfo) == "too_many_pixels"
    assert excinfo.value.fields["width"] == 101
    assert decode_image(encode(textured(100, 100), ".png"), None, max_pixels=100 * 100).shape == (100, 100, 3)


@pytest.mark.parametrize(("width", "height"), [(1, 1), (7, 100), (100, 7), (0, 0)])
def test_decode_image_refuses_too_small(width: int, height: int) -> None:
    data = png_header(width, height) if width == 0 else encode(textured(width, height), ".png")
    with pytest.raises(ImageDecodeError) as excinfo:
        decode_image(data, "image/png", max_pixels=LIMIT, min_side=8)
    assert reason_of(excinfo) == "too_small"


def test_decode_image_accepts_the_minimum_side() -> None:
    assert decode_image(encode(textured(8, 8), ".png"), None, max_pixels=LIMIT, min_side=8).shape == (8, 8, 3)


@pytest.mark.parametrize("ext", [".jpg", ".png"])
@pytest.mark.parametrize("keep", [0.5, 0.98])
def test_decode_image_refuses_truncated_data(ext: str, keep: float) -> None:
    data = encode(textured(120, 90), ext)
    with pytest.raises(ImageDecodeError) as excinfo:
        decode_image(data[:int(len(data) * keep)], None, max_pixels=LIMIT)
    assert reason_of(excinfo) in ("truncated", "undecodable")


def test_decode_image_refuses_a_jpeg_without_its_end_marker_as_truncated() -> None:
    data = encode(textured(120, 90), ".jpg")
    assert data.endswith(b"\xff\xd9")
    with pytest.raises(ImageDecodeError) as excinfo:
        decode_image(data[:-2], None, max_pixels=LIMIT)
    assert reason_of(excinfo) == "truncated"


def test_decode_image_refuses_corrupt_png_data() -> None:
    data = bytearray(encode(textured(60, 60), ".png"))
    data[40:-20] = bytes(len(data) - 60)  # zero the compressed pixels, keep header and IEND
    with pytest.raises(ImageDecodeError) as excinfo:
        decode_image(bytes(data), None, max_pixels=LIMIT)
    assert reason_of(excinfo) == "undecodable"


# --- letterbox geometry -------------------------------------------------------------

def test_letterbox_affine_known_answers() -> None:
    # 300x150, pad 1: side 300, scale 220/300, centre (150, 75) -> (110, 110).
    s = 220 / 300
    np.testing.assert_allclose(letterbox_affine(300, 150), [[s, 0, 0], [0, s, 110 - 75 * s]], atol=1e-12)
    # pad 1.4: side 420, scale 220/420.
    s = 220 / 420
    np.testing.assert_allclose(letterbox_affine(300, 150, 1.4), [[s, 0, 110 - 150 * s], [0, s, 110 - 75 * s]],
                               atol=1e-12)
    np.testing.assert_allclose(letterbox_affine(220, 220), [[1, 0, 0], [0, 1, 0]], atol=1e-12)


@pytest.mark.parametrize("pad", [0.99, float("nan"), float("inf")])
def test_letterbox_affine_refuses_bad_pad(pad: float) -> None:
    with pytest.raises(ValueError):
        letterbox_affine(100, 100, pad)


def test_letterbox_image_places_a_wide_image_in_the_middle_band() -> None:
    # A white 300x150 image fills 150 * 220/300 = 110 rows: rows 55..164 of the crop.
    crop, affine = letterbox_image(np.full((150, 300, 3), 255, np.uint8))
    assert crop.shape == (220, 220, 3)
    assert (crop[55:165] == 255).all()
    assert (crop[:54] == 0).all() and (crop[165:] == 0).all()
    np.testing.assert_allclose(affine, letterbox_affine(300, 150))


def test_letterbox_image_of_a_220_square_is_the_identity() -> None:
    image = textured(220, 220)
    crop, _ = letterbox_image(image)
    np.testing.assert_array_equal(crop, image)


def test_letterbox_image_tall_image_with_pad() -> None:
    # 100 wide x 200 tall, pad 2: side 400, scale 0.55; the image spans columns
    # 110 +- 50*0.55 = 82.5..137.5 and rows 110 +- 100*0.55 = 55..165.
    crop, _ = letterbox_image(np.full((200, 100, 3), 200, np.uint8), pad=2.0)
    assert (crop[60:160, 85:135] == 200).all()
    assert (crop[:, :81] == 0).all() and (crop[:, 139:] == 0).all()
    assert (crop[:54] == 0).all() and (crop[166:] == 0).all()


def test_crop_points_to_image_known_answers() -> None:
    # 300x150: crop (0,0) -> (0,-75); (110,110) -> centre (150,75); (55,165) -> (75,150).
    points = np.array([[0.0, 0.0], [110.0, 110.0], [55.0, 165.0], [220.0, 220.0]])
    np.testing.assert_allclose(crop_points_to_image(points, letterbox_affine(300, 150)),
                               [[0, -75], [150, 75], [75, 150], [300, 225]], atol=1e-9)
    # pad 1.4: side 420, 420/220 image px per crop px around (150, 75).
    np.testing.assert_allclose(crop_points_to_image(points, letterbox_affine(300, 150, 1.4)),
                               [[-60, -135], [150, 75], [45, 180], [360, 285]], atol=1e-9)


def test_crop_points_to_image_round_trip_batch() -> None:
    affine = letterbox_affine(333, 123, 1.3)
    points = np.random.default_rng(1).uniform(-50, 400, (5, 14, 2))
    np.testing.assert_allclose(crop_points_to_image(apply_affine(points, affine), affine), points, atol=1e-9)


def test_jpeg_segments_walks_the_header_by_hand():
    # SOI, APP0 (length 4), a fill byte, RST0 (no length), SOF0 (length 8), SOS: the scan ends the walk.
    data = (b"\xff\xd8" + b"\xff\xe0\x00\x04ab" + b"\xff" + b"\xff\xd0" + b"\xff\xc0\x00\x08" + bytes(6)
            + b"\xff\xda\x00\x0c")
    assert list(jpeg_segments(data)) == [(0xE0, 2, 4), (0xC0, 11, 8), (0xDA, 21, 0)]
    with pytest.raises(ImageDecodeError, match="marker expected at byte 2"):
        list(jpeg_segments(b"\xff\xd8\x00\x00"))
    with pytest.raises(ImageDecodeError, match="has length 1"):
        list(jpeg_segments(b"\xff\xd8\xff\xe0\x00\x01"))


def test_decode_image_refuses_a_cut_jpeg_given_its_end_marker_again_as_truncated() -> None:
    data = encode(textured(120, 90), ".jpg")
    with pytest.raises(ImageDecodeError) as excinfo:
        decode_image(data[:len(data) // 2] + b"\xff\xd9", None, max_pixels=LIMIT)
    assert reason_of(excinfo) == "truncated"
    assert "MCUs" in str(excinfo.value)
