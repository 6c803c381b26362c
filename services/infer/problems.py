"""The one place where the inference service turns errors into RFC 9457 problem details.

Every error answer is ``application/problem+json`` with the members
``type``, ``title``, ``status`` and ``detail`` (and ``instance``, the request
path), plus extension members: ``reason`` (a stable slug, also the last part
of ``type``) and the error's structured fields (limits, sizes, the list of
invalid parameters). HTTP errors with nothing more to say (404, 405) use
``type: "about:blank"`` and the status phrase as title, as RFC 9457 asks.

What maps where:
- ``shared.errors.ImageDecodeError``: 415 for reason ``unsupported_type``,
  422 for the others (see ``shared.imaging``);
- other ``shared.errors.InvalidInputError``: 422;
- ``RequestProblem`` (raised by the routes: upload size, media type, form): its status;
- FastAPI's ``RequestValidationError`` (query k, pad): 422;
- Starlette's ``HTTPException`` (404, 405, ...): its status;
- anything else: 500, logged with its traceback.
"""

from __future__ import annotations

import logging
from http import HTTPStatus

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from shared.errors import ImageDecodeError, InvalidInputError

log = logging.getLogger("services.infer")

PROBLEM_MEDIA_TYPE = "application/problem+json"
#: Problem types are tag URIs (RFC 4151): stable names that need no web server.
TYPE_PREFIX = "urn:mocap-synth:problem:"

#: reason -> (status, title).
REASONS: dict[str, tuple[int, str]] = {
    "unsupported_type": (415, "Unsupported image type"),
    "not_multipart": (415, "Request body is not multipart/form-data"),
    "upload_too_large": (413, "Upload too large"),
    "empty": (422, "Empty image"),
    "undecodable": (422, "Undecodable image"),
    "truncated": (422, "Truncated image"),
    "too_small": (422, "Image too small"),
    "too_many_pixels": (422, "Image has too many pixels"),
    "bad_multipart": (422, "Malformed multipart body"),
    "missing_image": (422, "Missing image field"),
    "invalid_parameters": (422, "Invalid request parameters"),
    "invalid_input": (422, "Invalid input"),
    "model_not_loaded": (503, "Model not loaded"),
    "internal_error": (500, "Internal server error"),
}


class Problem(BaseModel):
    """An RFC 9457 problem details object."""

    model_config = ConfigDict(extra="allow")

    type: str = Field(description="A URI naming the problem type; 'about:blank' for bare HTTP errors.")
    title: str = Field(description="A short summary of the problem type.")
    status: int = Field(description="The HTTP status code.")
    detail: str = Field(description="What went wrong with this request, for a person.")
    instance: str | None = Field(None, description="The request path.")
    reason: str | None = Field(None, description="A stable slug of the problem type.")


class RequestProblem(Exception):
    """A request refused for an HTTP-level reason: its size, media type or form."""

    def __init__(self, reason: str, detail: str, **fields: object) -> None:
        super().__init__(detail)
        self.reason, self.detail, self.fields = reason, detail, fields


class ProblemResponse(JSONResponse):
    media_type = PROBLEM_MEDIA_TYPE


def problem_response(request: Request, reason: str | None, detail: str, status: int | None = None,
                     **fields: object) -> ProblemResponse:
    """A problem+json response; ``reason`` None means a bare HTTP error of ``status``."""
    if reason is None:
        assert status is not None
        type_, title = "about:blank", HTTPStatus(status).phrase
    else:
        status_of_reason, title = REASONS[reason]
        status = status or status_of_reason
        type_ = TYPE_PREFIX + reason.replace("_", "-")
    body = {**fields, "type": type_, "title": title, "status": status, "detail": detail,
            "instance": request.url.path}
    if reason is not None:
        body["reason"] = reason
    return ProblemResponse(body, status_code=status)


async def _image_error(request: Request, err: ImageDecodeError) -> ProblemResponse:
    reason = str(err.fields.get("reason", "undecodable"))
    fields = {k: v for k, v in err.fields.items() if k != "reason"}
    return problem_response(request, reason if reason in REASONS else "undecodable", err.message, **fields)


async def _invalid_input(request: Request, err: InvalidInputError) -> ProblemResponse:
    return problem_response(request, "invalid_input", err.message, **err.fields)


async def _request_problem(request: Request, err: RequestProblem) -> ProblemResponse:
    return problem_response(request, err.reason, err.detail, **err.fields)


async def _validation_error(request: Request, err: RequestValidationError) -> ProblemResponse:
    errors = [{"loc": [str(part) for part in e.get("loc", ())], "msg": str(e.get("msg", "")),
               "type": str(e.get("type", ""))} for e in err.errors()]
    detail = "; ".join(f"{'.'.join(e['loc'])}: {e['msg']}" for e in errors) or "invalid request"
    return problem_response(request, "invalid_parameters", detail, errors=errors)


async def _http_error(request: Request, err: StarletteHTTPException) -> ProblemResponse:
    response = problem_response(request, None, str(err.detail), status=err.status_code)
    response.headers.update(err.headers or {})
    return response


async def _unexpected(request: Request, err: Exception) -> ProblemResponse:
    log.exception("unhandled error on %s %s", request.method, request.url.path)
    return problem_response(request, "internal_error", "the server failed to answer this request")


def install_problem_handlers(app: FastAPI) -> None:
    """Register the mapping above on ``app``."""
    app.add_exception_handler(ImageDecodeError, _image_error)
    app.add_exception_handler(InvalidInputError, _invalid_input)
    app.add_exception_handler(RequestProblem, _request_problem)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _unexpected)


def problem_example(reason: str, detail: str, instance: str, **fields: object) -> dict:
    """An example problem body, as the handlers above would write it."""
    status, title = REASONS[reason]
    return {**fields, "type": TYPE_PREFIX + reason.replace("_", "-"), "title": title, "status": status,
            "detail": detail, "instance": instance, "reason": reason}


def problem_responses(examples: dict[int, list[dict]]) -> dict:
    """The OpenAPI ``responses`` entries of problem statuses, with named examples.

    examples: status -> example bodies (from ``problem_example``).
    """
    return {
        status: {
            "description": HTTPStatus(status).phrase,
            "content": {PROBLEM_MEDIA_TYPE: {
                "schema": {"$ref": "#/components/schemas/Problem"},
                "examples": {body["reason"]: {"summary": body["title"], "value": body} for body in bodies},
            }},
        }
        for status, bodies in sorted(examples.items())
    }


def add_problem_schema(openapi: dict) -> dict:
    """Put the Problem schema into an OpenAPI document's components (the responses refer to it)."""
    schemas = openapi.setdefault("components", {}).setdefault("schemas", {})
    schemas["Problem"] = Problem.model_json_schema(ref_template="#/components/schemas/{model}")
    return openapi
