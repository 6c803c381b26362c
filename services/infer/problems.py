"""The inference service's problem types and how its errors map to them (``services.common.problems``).

===================  ======  ==========================================================
slug                 status  when
===================  ======  ==========================================================
unsupported-type     415     the image part is not JPEG or PNG (``shared.imaging``)
not-multipart        415     the body is not multipart/form-data
upload-too-large     413     the body is over ``INFER_MAX_UPLOAD_BYTES``
empty                422     the image part is empty
undecodable          422     the image cannot be decoded
truncated            422     the image stops early
too-small            422     a side is under ``INFER_MIN_SIDE`` px
too-many-pixels      422     width * height is over ``INFER_MAX_PIXELS``
bad-multipart        422     the multipart body cannot be parsed
missing-image        422     no file field ``image``
invalid-parameters   422     a query parameter (k, pad) is out of range
invalid-input        422     another ``shared.errors.InvalidInputError`` (k over the model's top_k)
model-not-loaded     503     the model is not loaded (yet)
busy                 503     the bytes or pixels in flight are at their bound (``Retry-After``)
internal-error       500     anything else (logged with its traceback)
===================  ======  ==========================================================

Each ``type`` is ``urn:mocap-synth:problem:<slug>``; each body also has the
member ``reason``, the slug in snake case (``upload_too_large``).
"""

from __future__ import annotations

from services.common.problems import Answer, Mapper, ProblemCatalog
from shared.errors import ImageDecodeError, InvalidInputError

CATALOG = ProblemCatalog(
    reasons={
        "unsupported-type": (415, "Unsupported image type"),
        "not-multipart": (415, "Request body is not multipart/form-data"),
        "upload-too-large": (413, "Upload too large"),
        "empty": (422, "Empty image"),
        "undecodable": (422, "Undecodable image"),
        "truncated": (422, "Truncated image"),
        "too-small": (422, "Image too small"),
        "too-many-pixels": (422, "Image has too many pixels"),
        "bad-multipart": (422, "Malformed multipart body"),
        "missing-image": (422, "Missing image field"),
        "invalid-parameters": (422, "Invalid request parameters"),
        "invalid-input": (422, "Invalid input"),
        "model-not-loaded": (503, "Model not loaded"),
        "busy": (503, "Server busy"),
        "internal-error": (500, "Internal server error"),
    },
    invalid_request="invalid-parameters", internal="internal-error", reason_member=True)


def _image_error(err: ImageDecodeError) -> Answer:
    # shared.imaging names its reasons in snake case (too_small): the same slugs.
    slug = str(err.fields.get("reason", "undecodable")).replace("_", "-")
    fields = {k: v for k, v in err.fields.items() if k != "reason"}
    return Answer(slug if slug in CATALOG.reasons else "undecodable", err.message, fields)


def _invalid_input(err: InvalidInputError) -> Answer:
    return Answer("invalid-input", err.message, dict(err.fields))


MAPPERS: list[tuple[type[Exception], Mapper]] = [
    (ImageDecodeError, _image_error),
    (InvalidInputError, _invalid_input),
]

_E = "/estimate"
#: Example problem answers of the upload routes, for the OpenAPI document.
UPLOAD_PROBLEMS = {
    413: [CATALOG.example("upload-too-large", "the request body is over the limit of 10485760 bytes "
                          "(Content-Length is 12000000)", _E, limit_bytes=10485760)],
    415: [CATALOG.example("unsupported-type", "content type 'text/plain' is not an accepted image type; "
                          "send image/jpeg or image/png", _E, content_type="text/plain"),
          CATALOG.example("not-multipart", "the body is application/json; send multipart/form-data with "
                          "the image in the field 'image'", _E, content_type="application/json")],
    422: [CATALOG.example("too-small", "the image is 1x1 px; at least 8 px a side is needed", _E,
                          width=1, height=1, min_side=8),
          CATALOG.example("invalid-parameters", "query.k: Input should be less than or equal to 50", _E,
                          errors=[{"loc": ["query", "k"], "msg": "Input should be less than or equal to 50",
                                   "type": "less_than_equal"}]),
          CATALOG.example("missing-image", "the multipart body has no field 'image'", _E, fields=[])],
    503: [CATALOG.example("model-not-loaded", "the model is not loaded", _E),
          CATALOG.example("busy", "the server is busy: 67108864 upload bytes in flight, the bound is 67108864 "
                          "(INFER_MAX_UPLOAD_BYTES_IN_FLIGHT); retry in 1 s", _E, budget="upload bytes",
                          limit=67108864)],
}


def with_instance(examples: dict[int, list[dict]], instance: str) -> dict[int, list[dict]]:
    """The same examples, answered on the path ``instance``."""
    return {status: [{**body, "instance": instance} for body in bodies] for status, bodies in examples.items()}
