"""Reading an upload: the multipart field ``image``, counted while it arrives.

Uploads are read by the route itself, not by FastAPI's form machinery: the
body is counted while it arrives and refused with 413 as soon as it passes
the limit (or at once, when its Content-Length says so), and only then
parsed as multipart.
"""

from __future__ import annotations

from collections.abc import AsyncIterator

from fastapi import Request
from python_multipart.exceptions import FormParserError
from starlette.datastructures import Headers, UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser

from services.common.problems import RequestProblem


class _InMemoryMultiPartParser(MultiPartParser):
    """Starlette's multipart parser, keeping the (already size-bounded) file part in memory."""

    def __init__(self, headers: Headers, stream: AsyncIterator[bytes], max_bytes: int) -> None:
        super().__init__(headers, stream, max_files=1, max_fields=16)
        self.spool_max_size = max_bytes


async def _bounded(stream: AsyncIterator[bytes], max_bytes: int) -> AsyncIterator[bytes]:
    """The request body chunks, refused with 413 once more than max_bytes arrived."""
    received = 0
    async for chunk in stream:
        received += len(chunk)
        if received > max_bytes:
            raise _too_large(max_bytes, f"more than {max_bytes} bytes arrived")
        yield chunk


def _too_large(max_bytes: int, what: str) -> RequestProblem:
    return RequestProblem("upload-too-large", f"the request body is over the limit of {max_bytes} bytes "
                                              f"({what})", limit_bytes=max_bytes)


async def read_image_part(request: Request, max_bytes: int) -> tuple[bytes, str | None]:
    """The bytes and declared Content-Type of the multipart field ``image``.

    Raises RequestProblem: 413 over max_bytes (whole body), 415 for a body
    that is not multipart/form-data, 422 for a malformed body or a missing
    (or non-file) ``image`` field.
    """
    content_type = request.headers.get("content-type", "")
    if content_type.split(";", 1)[0].strip().lower() != "multipart/form-data":
        raise RequestProblem("not-multipart", f"the body is {content_type or 'untyped'}; send "
                                              "multipart/form-data with the image in the field 'image'",
                             content_type=content_type)
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > max_bytes:
        raise _too_large(max_bytes, f"Content-Length is {declared}")
    parser = _InMemoryMultiPartParser(request.headers, _bounded(request.stream(), max_bytes), max_bytes)
    try:
        form = await parser.parse()
    except (MultiPartException, FormParserError) as err:
        raise RequestProblem("bad-multipart", f"the multipart body cannot be parsed: {err}") from err
    try:
        part = form.get("image")
        if part is None:
            raise RequestProblem("missing-image", "the multipart body has no field 'image'",
                                 fields=sorted(form.keys()))
        if not isinstance(part, UploadFile):
            raise RequestProblem("missing-image", "the field 'image' must be a file part (with a filename)")
        return await part.read(), part.content_type
    finally:
        await form.close()
