"""The one place that turns errors into RFC 9457 ``application/problem+json`` answers.

Domain code raises shared.errors (and the job errors of ``jobs``); request
validation raises FastAPI's RequestValidationError; Redis raises
ConnectionError when it is down. Each maps to one problem type here. Problem
``type`` URIs are URNs (``urn:mocap-synth:problem:<slug>``) for the service's
own problems and ``about:blank`` for plain HTTP errors (RFC 9457, 4.2.1).
"""

from __future__ import annotations

import logging
from http import HTTPStatus

import redis
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from shared.errors import DataSourceError, InvalidInputError, PathOutsideRootError, PoseError
from services.synth.jobs import JobConflictError, UnknownJobError
from services.synth.schemas import Problem

log = logging.getLogger(__name__)

PROBLEM_JSON = "application/problem+json"
TYPE_PREFIX = "urn:mocap-synth:problem:"


class NotAuthenticatedError(Exception):
    """A request that needs the API token came without it, or with a wrong one."""


# Most specific first: the first class an error is an instance of decides.
DOMAIN_PROBLEMS: list[tuple[type[Exception], int, str, str]] = [
    (PathOutsideRootError, 422, "path-outside-root", "Path outside the configured root"),
    (DataSourceError, 422, "source-not-found", "Source missing or unreadable"),
    (InvalidInputError, 422, "invalid-spec", "Invalid job spec"),
    (UnknownJobError, 404, "job-not-found", "Unknown job"),
    (JobConflictError, 409, "conflict", "Conflict with the current state"),
    (PoseError, 500, "internal-error", "Internal error"),
]

# Responses to declare in the OpenAPI document of each route.
PROBLEM_CONTENT = {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}}


def problem_responses(*statuses: int) -> dict[int, dict]:
    """OpenAPI ``responses=`` entries for the problem answers a route can give."""
    return {s: {"content": PROBLEM_CONTENT, "description": HTTPStatus(s).phrase + " (problem details)"}
            for s in statuses}


def add_problem_schema(app: FastAPI) -> None:
    """Make the app's OpenAPI document define the Problem schema that problem_responses refer to."""
    build = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = build()
            schema.setdefault("components", {}).setdefault("schemas", {})["Problem"] = \
                Problem.model_json_schema(ref_template="#/components/schemas/{model}")
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi


def problem_response(status: int, title: str, detail: str, slug: str | None = None,
                     headers: dict[str, str] | None = None, **extensions: object) -> JSONResponse:
    """A problem+json response; ``slug`` None gives the type ``about:blank``."""
    body = Problem(type=TYPE_PREFIX + slug if slug else "about:blank", title=title, status=status,
                   detail=detail, **extensions)
    return JSONResponse(body.model_dump(exclude_none=True), status_code=status, headers=headers,
                        media_type=PROBLEM_JSON)


def _validation_errors(exc: RequestValidationError) -> list[dict]:
    # 'input' and 'ctx' may hold values that are not JSON; loc and msg say enough.
    return [{"loc": [str(p) for p in e.get("loc", ())], "msg": e.get("msg", ""), "type": e.get("type", "")}
            for e in exc.errors()]


def install_problem_handlers(app: FastAPI) -> None:
    """Register the exception handlers that answer every error with problem+json."""
    add_problem_schema(app)

    @app.exception_handler(RequestValidationError)
    async def on_validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = _validation_errors(exc)
        detail = "; ".join(f"{'.'.join(e['loc'])}: {e['msg']}" for e in errors[:5]) or "invalid request"
        return problem_response(422, "Invalid request", detail, "validation-error", errors=errors)

    @app.exception_handler(PoseError)
    async def on_domain(request: Request, exc: PoseError) -> JSONResponse:
        for cls, status, slug, title in DOMAIN_PROBLEMS:
            if isinstance(exc, cls):
                break
        if status >= 500:
            log.error("unexpected domain error: %s", exc, exc_info=exc)
        fields = {k: v for k, v in exc.fields.items() if k not in Problem.model_fields}
        return problem_response(status, title, exc.message, slug, **fields)

    @app.exception_handler(NotAuthenticatedError)
    async def on_auth(request: Request, exc: NotAuthenticatedError) -> JSONResponse:
        return problem_response(401, "Not authenticated", str(exc), "not-authenticated",
                                headers={"WWW-Authenticate": "Bearer"})

    @app.exception_handler(redis.ConnectionError)
    @app.exception_handler(redis.TimeoutError)
    async def on_redis_down(request: Request, exc: redis.RedisError) -> JSONResponse:
        log.warning("Redis unavailable: %s", exc)
        return problem_response(503, "Job store unavailable",
                                "Redis is not reachable; nothing was changed, retry later.",
                                "store-unavailable", headers={"Retry-After": "5"})

    @app.exception_handler(StarletteHTTPException)
    async def on_http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        title = HTTPStatus(exc.status_code).phrase
        detail = exc.detail if isinstance(exc.detail, str) else title
        return problem_response(exc.status_code, title, detail, headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def on_unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem_response(500, "Internal error", "The server failed to handle the request.",
                                "internal-error")
