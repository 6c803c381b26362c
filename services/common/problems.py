"""RFC 9457 problem details, the same way for both HTTP services.

Every error answer is ``application/problem+json`` with the members ``type``,
``title``, ``status``, ``detail`` and ``instance`` (the request path), and the
error's structured fields as extension members (limits, sizes, the list of
invalid parameters, ...).

One slug style, one type-URI scheme:

- a problem type is named by a kebab-case slug (``upload-too-large``,
  ``path-outside-root``);
- its ``type`` is the tag URN ``urn:mocap-synth:problem:<slug>``, a stable name
  that needs no web server;
- HTTP errors with nothing more to say (404 of an unknown path, 405) have
  ``type: "about:blank"`` and the status phrase as title (RFC 9457, 4.2.1).

Each service brings its own ``ProblemCatalog`` (its table of slugs, statuses
and titles) and its own exception mappers; the handlers that turn request
validation errors, Starlette HTTP errors, ``RequestProblem`` and unexpected
exceptions into answers are shared. The inference service also writes the
member ``reason``: its slug in snake case (``upload_too_large``), which its
clients have read since its first version. The synth service has no such
member; there ``reason``, when present, is a field of the domain error (what
exactly was wrong with a path, say).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from http import HTTPStatus

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("services.problems")

PROBLEM_MEDIA_TYPE = "application/problem+json"
TYPE_PREFIX = "urn:mocap-synth:problem:"
#: Members of every problem body; an error's fields never overwrite them.
CORE_MEMBERS = frozenset({"type", "title", "status", "detail", "instance"})


def type_uri(slug: str | None) -> str:
    """The ``type`` of a problem: ``urn:mocap-synth:problem:<slug>``, or ``about:blank`` for None."""
    return TYPE_PREFIX + slug if slug else "about:blank"


class Problem(BaseModel):
    """An RFC 9457 problem details object; extension members may follow."""

    model_config = ConfigDict(extra="allow")

    type: str = Field(description="A URI naming the problem type; 'about:blank' for bare HTTP errors.")
    title: str = Field(description="A short summary of the problem type.")
    status: int = Field(description="The HTTP status code.")
    detail: str = Field(description="What went wrong with this request, for a person.")
    instance: str | None = Field(None, description="The request path.")
    reason: str | None = Field(None, description="infer: the slug of the type, in snake case; synth: what "
                                                 "exactly the domain error refused, when it says.")


class ProblemResponse(JSONResponse):
    media_type = PROBLEM_MEDIA_TYPE


class RequestProblem(Exception):
    """A request refused at the HTTP edge (its size, media type, form or credentials), by slug."""

    def __init__(self, slug: str, detail: str, headers: dict[str, str] | None = None, **fields: object) -> None:
        super().__init__(detail)
        self.slug, self.detail, self.headers, self.fields = slug, detail, headers, fields


@dataclass(frozen=True)
class Answer:
    """What an exception mapper says about an error: the slug, the detail, extension fields, headers."""

    slug: str
    detail: str
    fields: dict[str, object] = field(default_factory=dict)
    headers: dict[str, str] | None = None


@dataclass(frozen=True)
class ProblemCatalog:
    """A service's problem types.

    reasons: slug -> (status, title). invalid_request and internal: the slugs
    of request validation errors and of unexpected exceptions.
    reason_member: also write the member ``reason`` (the slug in snake case).
    """

    reasons: dict[str, tuple[int, str]]
    invalid_request: str
    internal: str
    reason_member: bool = False

    def body(self, slug: str, detail: str, instance: str | None, fields: dict[str, object] | None = None) -> dict:
        """The problem body of ``slug`` (the extension fields first, then the core members)."""
        status, title = self.reasons[slug]
        reserved = CORE_MEMBERS | ({"reason"} if self.reason_member else set())
        body = {**{k: v for k, v in (fields or {}).items() if k not in reserved},
                "type": type_uri(slug), "title": title, "status": status, "detail": detail}
        if instance is not None:
            body["instance"] = instance
        if self.reason_member:
            body["reason"] = slug.replace("-", "_")
        return body

    def response(self, request: Request, slug: str, detail: str, headers: dict[str, str] | None = None,
                 fields: dict[str, object] | None = None) -> ProblemResponse:
        """The problem+json answer of ``slug`` to ``request``."""
        body = self.body(slug, detail, request.url.path, fields)
        return ProblemResponse(body, status_code=body["status"], headers=headers)

    def example(self, slug: str, detail: str, instance: str, **fields: object) -> dict:
        """An example body for the OpenAPI document, as the handlers would write it."""
        return self.body(slug, detail, instance, fields)


def bare_response(request: Request, status: int, detail: str | None,
                  headers: dict[str, str] | None = None) -> ProblemResponse:
    """An ``about:blank`` problem answer of ``status``."""
    title = HTTPStatus(status).phrase
    body = {"type": type_uri(None), "title": title, "status": status, "detail": detail or title,
            "instance": request.url.path}
    return ProblemResponse(body, status_code=status, headers=headers)


def validation_errors(err: RequestValidationError) -> list[dict]:
    """FastAPI's validation errors as JSON: loc, msg and type ('input' and 'ctx' may not be JSON)."""
    return [{"loc": [str(part) for part in e.get("loc", ())], "msg": str(e.get("msg", "")),
             "type": str(e.get("type", ""))} for e in err.errors()]


Mapper = Callable[[Exception], Answer]


def domain_mapper(table: Iterable[tuple[type[Exception], str]], catalog: ProblemCatalog) -> Mapper:
    """A mapper of ``shared.errors`` exceptions: the first class of ``table`` an error is an instance of
    gives the slug; the error's message is the detail and its fields the extension members."""
    table = list(table)

    def answer(err: Exception) -> Answer:
        slug = next(s for cls, s in table if isinstance(err, cls))
        if catalog.reasons[slug][0] >= 500:
            log.error("unexpected domain error: %s", err, exc_info=err)
        return Answer(slug, getattr(err, "message", str(err)), dict(getattr(err, "fields", {})))

    return answer


def install_problem_handlers(app: FastAPI, catalog: ProblemCatalog,
                             mappers: Iterable[tuple[type[Exception], Mapper]] = ()) -> None:
    """Answer every error of ``app`` with problem+json, and define the Problem schema in its OpenAPI.

    mappers: the service's own exception classes and how each maps to an Answer.
    """
    def handler(mapper: Mapper) -> Callable:
        async def handle(request: Request, err: Exception) -> ProblemResponse:
            a = mapper(err)
            return catalog.response(request, a.slug, a.detail, a.headers, a.fields)
        return handle

    for cls, mapper in mappers:
        app.add_exception_handler(cls, handler(mapper))
    app.add_exception_handler(RequestProblem, handler(lambda e: Answer(e.slug, e.detail, e.fields, e.headers)))
    app.add_exception_handler(RequestValidationError, handler(lambda e: _invalid_request(catalog, e)))

    async def http_error(request: Request, err: StarletteHTTPException) -> ProblemResponse:
        detail = err.detail if isinstance(err.detail, str) else None
        return bare_response(request, err.status_code, detail, getattr(err, "headers", None))

    async def unexpected(request: Request, err: Exception) -> ProblemResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return catalog.response(request, catalog.internal, "the server failed to answer this request")

    app.add_exception_handler(StarletteHTTPException, http_error)
    app.add_exception_handler(Exception, unexpected)
    add_problem_schema(app)


def _invalid_request(catalog: ProblemCatalog, err: RequestValidationError) -> Answer:
    errors = validation_errors(err)
    detail = "; ".join(f"{'.'.join(e['loc'])}: {e['msg']}" for e in errors[:5]) or "invalid request"
    return Answer(catalog.invalid_request, detail, {"errors": errors})


def add_problem_schema(app: FastAPI) -> None:
    """Make the app's OpenAPI document define the Problem schema that ``problem_responses`` refer to."""
    build = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = build()
            schema.setdefault("components", {}).setdefault("schemas", {})["Problem"] = \
                Problem.model_json_schema(ref_template="#/components/schemas/{model}")
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi


def problem_responses(*statuses: int, examples: dict[int, list[dict]] | None = None) -> dict[int, dict]:
    """OpenAPI ``responses=`` entries for the problem answers a route can give.

    statuses: statuses without examples; examples: status -> example bodies
    (from ``ProblemCatalog.example``), named by their slug.
    """
    examples = examples or {}
    out = {}
    for status in sorted(set(statuses) | set(examples)):
        content: dict = {"schema": {"$ref": "#/components/schemas/Problem"}}
        if examples.get(status):
            content["examples"] = {body["type"].rsplit(":", 1)[-1]: {"summary": body["title"], "value": body}
                                   for body in examples[status]}
        out[status] = {"description": HTTPStatus(status).phrase + " (problem details)",
                       "content": {PROBLEM_MEDIA_TYPE: content}}
    return out
