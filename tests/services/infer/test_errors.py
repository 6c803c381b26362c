"""Bad input to POST /estimate: each answer is problem+json with the status of docs/design.md, never a 500,
and the server keeps serving (every refusal is followed by a good request)."""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable, Iterator

import httpx
import pytest

from scripts.fixture_model import example_crop
from tests.services.infer.support import MAX_UPLOAD_BYTES, assert_problem, encode, upload, uniform

GOOD = encode(example_crop())
BOUNDARY = "test-boundary-7MA4YWxkTrZu0gW"


def png_header(width: int, height: int) -> bytes:
    """A PNG signature and IHDR chunk claiming width x height, and nothing else."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr
            + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr)))


def multipart(payload: bytes, name: str = "image", filename: str | None = "crop.jpg",
              content_type: str = "image/jpeg") -> bytes:
    """A multipart/form-data body with one part (boundary BOUNDARY)."""
    disposition = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
    head = f"--{BOUNDARY}\r\nContent-Disposition: {disposition}\r\nContent-Type: {content_type}\r\n\r\n"
    return head.encode() + payload + f"\r\n--{BOUNDARY}--\r\n".encode()


def chunks(body: bytes, size: int = 64 * 1024) -> Iterator[bytes]:
    for i in range(0, len(body), size):
        yield body[i:i + size]


MULTIPART = {"content-type": f"multipart/form-data; boundary={BOUNDARY}"}
TRUNCATED_JPEG = encode(example_crop(), ".jpg")[:-300]
OVERSIZE = multipart(b"\xff\xd8\xff" + bytes(MAX_UPLOAD_BYTES + 1000))

# name -> (request(client) -> response, status, reason)
CASES: dict[str, tuple[Callable[[httpx.Client], httpx.Response], int, str]] = {
    "over the upload limit (Content-Length)": (
        lambda c: c.post("/estimate", content=OVERSIZE, headers=MULTIPART), 413, "upload_too_large"),
    "over the upload limit (chunked, counted while read)": (
        lambda c: c.post("/estimate", content=chunks(OVERSIZE), headers=MULTIPART), 413, "upload_too_large"),
    "declared text/plain": (
        lambda c: c.post("/estimate", files=upload(GOOD, "text/plain", "crop.txt")), 415, "unsupported_type"),
    "GIF bytes": (
        lambda c: c.post("/estimate", files=upload(b"GIF89a" + bytes(100), "image/gif", "a.gif")),
        415, "unsupported_type"),
    "GIF bytes declared as JPEG": (
        lambda c: c.post("/estimate", files=upload(b"GIF89a" + bytes(100), "image/jpeg")), 415, "unsupported_type"),
    "unknown bytes, octet-stream": (
        lambda c: c.post("/estimate", files=upload(b"%PDF-1.4 not an image", "application/octet-stream")),
        415, "unsupported_type"),
    "a JSON body": (
        lambda c: c.post("/estimate", json={"image": "aGVsbG8="}), 415, "not_multipart"),
    "empty image": (
        lambda c: c.post("/estimate", files=upload(b"", "image/png")), 422, "empty"),
    "declared JPEG, not a JPEG": (
        lambda c: c.post("/estimate", files=upload(b"this is not a jpeg", "image/jpeg")), 422, "undecodable"),
    "truncated JPEG": (
        lambda c: c.post("/estimate", files=upload(TRUNCATED_JPEG, "image/jpeg")), 422, "truncated"),
    "truncated JPEG with its end marker appended again": (
        lambda c: c.post("/estimate", files=upload(TRUNCATED_JPEG + b"\xff\xd9", "image/jpeg")), 422, "truncated"),
    "1x1 PNG": (
        lambda c: c.post("/estimate", files=upload(encode(uniform(1, 1, (9, 9, 9))))), 422, "too_small"),
    "zero-sized PNG header": (
        lambda c: c.post("/estimate", files=upload(png_header(0, 0))), 422, "too_small"),
    "7 px tall": (
        lambda c: c.post("/estimate", files=upload(encode(uniform(100, 7, (9, 9, 9))))), 422, "too_small"),
    "over the pixel limit (header only, a bomb)": (
        lambda c: c.post("/estimate", files=upload(png_header(30_000, 30_000))), 422, "too_many_pixels"),
    "k = 0": (lambda c: c.post("/estimate", params={"k": 0}, files=upload(GOOD)), 422, "invalid_parameters"),
    "k = 51": (lambda c: c.post("/estimate", params={"k": 51}, files=upload(GOOD)), 422, "invalid_parameters"),
    "k over the model's top_k (20)": (
        lambda c: c.post("/estimate", params={"k": 21}, files=upload(GOOD)), 422, "invalid_input"),
    "k not a number": (
        lambda c: c.post("/estimate", params={"k": "five"}, files=upload(GOOD)), 422, "invalid_parameters"),
    "pad < 1": (lambda c: c.post("/estimate", params={"pad": 0.99}, files=upload(GOOD)), 422, "invalid_parameters"),
    "pad NaN": (lambda c: c.post("/estimate", params={"pad": "nan"}, files=upload(GOOD)), 422, "invalid_parameters"),
    "pad over the maximum": (
        lambda c: c.post("/estimate", params={"pad": 1e300}, files=upload(GOOD)), 422, "invalid_parameters"),
    "no image field": (
        lambda c: c.post("/estimate", files={"picture": ("crop.png", GOOD, "image/png")}), 422, "missing_image"),
    "image as a text field": (
        lambda c: c.post("/estimate", content=multipart(b"hello", filename=None, content_type="text/plain"),
                         headers=MULTIPART), 422, "missing_image"),
    "malformed multipart": (
        lambda c: c.post("/estimate", content=b"garbage without boundaries", headers=MULTIPART),
        422, "bad_multipart"),
    "multipart without a boundary": (
        lambda c: c.post("/estimate", content=multipart(GOOD), headers={"content-type": "multipart/form-data"}),
        422, "bad_multipart"),
    "render: 1x1 PNG": (
        lambda c: c.post("/estimate/render", files=upload(encode(uniform(1, 1, (9, 9, 9))))), 422, "too_small"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_a_problem_and_the_server_keeps_serving(client: httpx.Client, case: str) -> None:
    request, status, reason = CASES[case]
    body = assert_problem(request(client), status)
    assert body["reason"] == reason
    assert body["type"].endswith(reason.replace("_", "-"))
    assert body["instance"] in ("/estimate", "/estimate/render")
    good = client.post("/estimate", params={"k": 1}, files=upload(GOOD))
    assert good.status_code == 200 and len(good.json()["hypotheses"]) == 1


def test_refusals_carry_their_limits(client: httpx.Client) -> None:
    body = assert_problem(client.post("/estimate", content=OVERSIZE, headers=MULTIPART), 413)
    assert body["limit_bytes"] == MAX_UPLOAD_BYTES
    body = assert_problem(client.post("/estimate", files=upload(png_header(30_000, 30_000))), 422)
    assert (body["width"], body["height"], body["max_pixels"]) == (30_000, 30_000, 1_000_000)
    body = assert_problem(client.post("/estimate", params={"k": 51, "pad": 0.5}, files=upload(GOOD)), 422)
    assert sorted(tuple(e["loc"]) for e in body["errors"]) == [("query", "k"), ("query", "pad")]


def test_an_upload_just_under_the_limit_is_read(client: httpx.Client) -> None:
    # A valid JPEG followed by padding inside the part: the body is within the limit, so it is parsed.
    jpeg = encode(example_crop(), ".jpg")
    body = multipart(jpeg + bytes(MAX_UPLOAD_BYTES - len(jpeg) - 400))
    assert len(body) <= MAX_UPLOAD_BYTES
    assert client.post("/estimate", content=chunks(body), headers=MULTIPART).status_code == 200


def test_unknown_routes_and_methods_are_problems_too(client: httpx.Client) -> None:
    body = assert_problem(client.get("/nope"), 404)
    assert body["type"] == "about:blank" and body["title"] == "Not Found"
    assert_problem(client.get("/estimate"), 405)


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_pad_that_is_not_a_finite_number_is_named_so(client: httpx.Client, value: str) -> None:
    body = assert_problem(client.post("/estimate", params={"pad": value}, files=upload(GOOD)), 422)
    assert body["errors"][0]["loc"] == ["query", "pad"] and "finite" in body["detail"]


@pytest.mark.parametrize("path", ["/healthz", "/readyz"])
def test_probes_answer_head(client: httpx.Client, path: str) -> None:
    r = client.head(path)
    assert r.status_code == 200 and r.content == b""
