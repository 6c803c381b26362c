"""shared.jpeg_scan: the Huffman tables by hand, and complete against cut JPEGs of every layout cv2 writes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from shared.jpeg_scan import FAST_BITS, install_table, scan_completeness


def textured(width: int, height: int, channels: int = 3, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (height, width, channels), dtype=np.uint8)
    return cv2.GaussianBlur(image, (5, 5), 0).reshape(height, width, channels).squeeze()


def encode(image: np.ndarray, *params: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, list(params))
    assert ok
    return buf.tobytes()


def test_install_table_of_the_standard_luminance_dc_table_by_hand() -> None:
    # ITU-T T.81 table K.3: one code of 2 bits (00), five of 3 (010..110), then one each of 4..9 bits.
    counts = np.array([0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0], np.uint8)
    symbols = np.arange(12, dtype=np.uint8)
    table, fast = np.zeros((2, 17), np.int32), np.zeros(1 << FAST_BITS, np.int32)
    install_table(counts, symbols, table, fast)
    # Largest code per length: 00, 110, 1110, 11110, ..., 111111110.
    assert table[0, 1:10].tolist() == [-1, 0b00, 0b110, 0b1110, 0b11110, 0b111110, 0b1111110, 0b11111110,
                                       0b111111110]
    assert table[0, 10:].tolist() == [-1] * 7
    # Code 011 (3 bits) is symbol 2; code 11110 (5 bits) is symbol 7.
    assert symbols[0b011 + table[1, 3]] == 2 and symbols[0b11110 + table[1, 5]] == 7
    # Every 12-bit prefix names the code it starts with.
    assert fast[0] == (2 << 8 | 0)  # 00...
    assert fast[0b011 << (FAST_BITS - 3)] == (3 << 8 | 2)
    assert fast[0b111111110 << (FAST_BITS - 9)] == (9 << 8 | 11)
    assert fast[(1 << FAST_BITS) - 1] == 0  # 1111...: no code


# (image, cv2 parameters, MCUs promised, by hand)
LAYOUTS = {
    "220x220 4:2:0": (textured(220, 220), (), 14 * 14),  # ceil(220 / 16) ** 2
    "121x93 4:2:0": (textured(121, 93), (), 8 * 6),
    "220x220 4:4:4": (textured(220, 220), (cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                                           cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444), 28 * 28),
    "121x93 restart every 3 MCUs": (textured(121, 93), (cv2.IMWRITE_JPEG_RST_INTERVAL, 3), 8 * 6),
    "grey 300x200": (textured(300, 200, 1), (), 38 * 25),  # one component: 8x8 MCUs
    "quality 100": (textured(64, 48), (cv2.IMWRITE_JPEG_QUALITY, 100), 4 * 3),
}


@pytest.mark.parametrize("name", LAYOUTS)
def test_a_complete_jpeg_codes_every_mcu_its_header_promises(name: str) -> None:
    image, params, mcus = LAYOUTS[name]
    assert scan_completeness(encode(image, *params)) == (mcus, mcus)


def test_restart_markers_are_walked() -> None:
    data = encode(textured(121, 93), cv2.IMWRITE_JPEG_RST_INTERVAL, 3)
    assert data.count(b"\xff\xd0") >= 1 and data.count(b"\xff\xd7") >= 1  # 47 markers, D0..D7 in turn
    assert scan_completeness(data) == (48, 48)


@pytest.mark.parametrize("name", LAYOUTS)
@pytest.mark.parametrize("keep", [0.3, 0.9])
def test_a_jpeg_cut_short_and_given_its_end_marker_again_is_incomplete(name: str, keep: float) -> None:
    image, params, mcus = LAYOUTS[name]
    data = encode(image, *params)
    cut = data[:int(len(data) * keep)] + b"\xff\xd9"
    assert cv2.imdecode(np.frombuffer(cut, np.uint8), cv2.IMREAD_UNCHANGED) is not None  # libjpeg only warns
    coded, promised = scan_completeness(cut)
    assert promised == mcus and coded < mcus


def test_a_jpeg_cut_inside_its_last_mcu_is_incomplete() -> None:
    data = encode(textured(64, 48), cv2.IMWRITE_JPEG_QUALITY, 95)
    assert scan_completeness(data[:-4] + b"\xff\xd9")[0] < 12


def test_progressive_jpegs_are_not_walked() -> None:
    assert scan_completeness(encode(textured(100, 80), cv2.IMWRITE_JPEG_PROGRESSIVE, 1)) is None
