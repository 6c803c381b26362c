"""Helpers of the infer tests: image bytes, upload parts, problem checks."""

from __future__ import annotations

import cv2
import httpx
import numpy as np

#: Limits of the test server, small so that the refusal tests stay cheap.
MAX_UPLOAD_BYTES = 1_000_000
MAX_PIXELS = 1_000_000


def encode(image: np.ndarray, ext: str = ".png") -> bytes:
    """PNG (lossless) or JPEG bytes of a BGR image."""
    ok, buf = cv2.imencode(ext, image)
    assert ok
    return buf.tobytes()


def upload(data: bytes, content_type: str = "image/png", filename: str = "crop.png") -> dict:
    """The ``files`` argument of httpx for one ``image`` part."""
    return {"image": (filename, data, content_type)}


def uniform(width: int, height: int, bgr: tuple[int, int, int]) -> np.ndarray:
    """A (height, width, 3) uint8 image of one BGR colour."""
    return np.full((height, width, 3), bgr, np.uint8)


def assert_problem(response: httpx.Response, status: int) -> dict:
    """Check an RFC 9457 answer of the given status; return its body."""
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json"
    body = response.json()
    assert body["status"] == status
    for member in ("type", "title", "detail"):
        assert isinstance(body[member], str) and body[member], member
    return body
