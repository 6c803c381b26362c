"""The inference service under hostile uploads, over real HTTP with its default limits: decode
amplification, bytes in flight, EXIF orientation."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from services.infer.admission import Budget
from services.infer.decoding import reduction
from services.common.problems import RequestProblem
from shared.orientation import jpeg_orientation
from scripts.fixture_model import example_crop, make_params
from tests.services.infer.support import assert_problem, encode, upload, uniform
from tests.support import uvicorn_server

PARAMS = make_params()
BYTES_IN_FLIGHT = 3_000_000


@pytest.fixture(scope="module")
def default_server(model_dir: Path) -> str:
    """The app with its default limits, but for a small bound on the bytes in flight."""
    env = {"INFER_MODEL_DIR": str(model_dir), "INFER_INTRA_OP_THREADS": "1",
           "INFER_MAX_UPLOAD_BYTES_IN_FLIGHT": str(BYTES_IN_FLIGHT)}
    with uvicorn_server("services.infer.app:app", env, ready_path="/readyz") as base:
        yield base


def with_orientation(jpeg: bytes, orientation: int) -> bytes:
    """JPEG bytes with an EXIF APP1 segment (one IFD entry: Orientation) right after SOI."""
    tiff = (b"II*\0" + (8).to_bytes(4, "little") + (1).to_bytes(2, "little")
            + (0x0112).to_bytes(2, "little") + (3).to_bytes(2, "little") + (1).to_bytes(4, "little")
            + orientation.to_bytes(2, "little") + b"\0\0" + (0).to_bytes(4, "little"))
    payload = b"Exif\0\0" + tiff
    return jpeg[:2] + b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload + jpeg[2:]


def test_a_huge_flat_png_is_refused_from_its_header(default_server: str) -> None:
    data = encode(uniform(6300, 6300, (90, 120, 150)))
    assert len(data) < 300_000  # small on the wire, 119 MB once decoded
    r = httpx.post(f"{default_server}/estimate", files=upload(data), timeout=30)
    body = assert_problem(r, 422)
    # A PNG decodes at full size: its own, lower limit.
    assert body["reason"] == "too_many_pixels" and body["max_pixels"] == 4_000_000 and "PNG" in body["detail"]
    jpeg = encode(uniform(5000, 3000, (90, 120, 150)), ".jpg")  # 15 MP
    body = assert_problem(httpx.post(f"{default_server}/estimate", files=upload(jpeg, "image/jpeg"), timeout=30), 422)
    assert body["reason"] == "too_many_pixels" and body["max_pixels"] == 12_000_000


def test_a_12_mp_jpeg_is_decoded_reduced_and_answered_in_its_own_frame(default_server: str) -> None:
    width, height = 4000, 3000
    data = encode(cv2.resize(example_crop(), (width, height)), ".jpg")
    assert reduction(width, height, 1024) == 2
    r = httpx.post(f"{default_server}/estimate", params={"k": 2}, files=upload(data, "image/jpeg"), timeout=60)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["image_size"] == [width, height]
    side = max(width, height)
    for h in body["hypotheses"]:
        p220 = PARAMS["poses_2d"][h["class_id"]].astype(float)
        expected = np.array([width / 2, height / 2]) + (p220 - 110.0) * side / 220.0
        # The fixture answers fixed crop points; decoded at half size, a reduced pixel's centre lies half a
        # full pixel from the full grid's (x_full = 2 x_half + 0.5), so the answer may move by that much.
        np.testing.assert_allclose(h["pose_2d"], expected, atol=0.51)


def test_uploads_beyond_the_bytes_in_flight_get_503_busy(default_server: str) -> None:
    host, port = default_server.removeprefix("http://").split(":")
    held = socket.create_connection((host, int(port)))
    try:
        # A slow client: it declares 2.5 MB and sends its first bytes only.
        held.sendall(b"POST /estimate HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\n"
                     b"Content-Length: 2500000\r\n\r\n--b\r\n")
        time.sleep(0.5)
        data = encode(example_crop(), ".jpg") + b"\0" * 900_000  # 0.9 MB: over the bound with the held one
        r = httpx.post(f"{default_server}/estimate", files=upload(data, "image/jpeg"), timeout=30)
        body = assert_problem(r, 503)
        assert body["reason"] == "busy" and body["limit"] == BYTES_IN_FLIGHT
        assert r.headers["retry-after"] == "1"
    finally:
        held.close()
    time.sleep(0.5)  # the server sees the disconnect and releases what the slow client held
    ok = httpx.post(f"{default_server}/estimate", files=upload(encode(example_crop()), "image/png"), timeout=30)
    assert ok.status_code == 200, ok.text


@pytest.mark.parametrize("route", ["/estimate", "/estimate/render"])
def test_exif_orientation_is_applied(default_server: str, route: str) -> None:
    stored = cv2.resize(example_crop(), (300, 200))  # the sensor's grid, landscape
    upright = cv2.rotate(stored, cv2.ROTATE_90_CLOCKWISE)  # what a viewer shows for Orientation 6
    rotated = with_orientation(encode(stored, ".jpg"), 6)
    assert jpeg_orientation(rotated) == 6
    answers = [httpx.post(f"{default_server}{route}", params={"k": 1},
                          files=upload(data, "image/jpeg"), timeout=30) for data in (rotated, encode(upright, ".jpg"))]
    assert [a.status_code for a in answers] == [200, 200]
    if route == "/estimate":
        a, b = (x.json() for x in answers)
        assert a["image_size"] == b["image_size"] == [200, 300]
        assert a["hypotheses"][0]["class_id"] == b["hypotheses"][0]["class_id"]
        np.testing.assert_allclose(a["hypotheses"][0]["pose_2d"], b["hypotheses"][0]["pose_2d"], atol=1e-6)
    else:
        pictures = [cv2.imdecode(np.frombuffer(x.content, np.uint8), cv2.IMREAD_COLOR) for x in answers]
        assert pictures[0].shape == pictures[1].shape
        assert np.abs(pictures[0].astype(int) - pictures[1].astype(int)).mean() < 3  # JPEG noise only


def test_budget_admits_within_its_bound_and_always_one() -> None:
    budget = Budget("decode pixels", 100, "INFER_MAX_DECODE_PIXELS_IN_FLIGHT")
    with budget.hold(60), budget.hold(40):
        assert budget.used == 100
        with pytest.raises(RequestProblem) as err, budget.hold(1):
            pass
        assert err.value.slug == "busy" and err.value.headers == {"Retry-After": "1"}
    assert budget.used == 0
    with budget.hold(500):  # alone, a request over the bound is admitted
        assert budget.used == 500
