"""The synth service's problem types and how its errors map to them (``services.common.problems``).

===================  ======  ==========================================================
slug                 status  when
===================  ======  ==========================================================
path-outside-root    422     a spec path leads out of its root (``shared.errors.PathOutsideRootError``)
source-not-found     422     a source is missing or unreadable (``DataSourceError``)
invalid-spec         422     a spec over the limits, or another ``InvalidInputError``
validation-error     422     the request body or a parameter fails the schema
not-authenticated    401     no or a wrong bearer token (with ``SYNTH_API_TOKEN`` set)
job-not-found        404     no job with this id
conflict             409     the output folder is taken, or the job is already over
store-unavailable    503     Redis is not reachable (``Retry-After: 5``)
internal-error       500     anything else (logged with its traceback)
===================  ======  ==========================================================

Each ``type`` is ``urn:mocap-synth:problem:<slug>``; the domain error's fields
(``path``, ``reason``, ``field``, ...) are extension members.
"""

from __future__ import annotations

import logging

import redis

from services.common.problems import Answer, Mapper, ProblemCatalog, RequestProblem, domain_mapper
from services.synth.jobs import JobConflictError, UnknownJobError
from shared.errors import DataSourceError, InvalidInputError, PathOutsideRootError, PoseError

log = logging.getLogger(__name__)

CATALOG = ProblemCatalog(
    reasons={
        "path-outside-root": (422, "Path outside the configured root"),
        "source-not-found": (422, "Source missing or unreadable"),
        "invalid-spec": (422, "Invalid job spec"),
        "validation-error": (422, "Invalid request"),
        "not-authenticated": (401, "Not authenticated"),
        "job-not-found": (404, "Unknown job"),
        "conflict": (409, "Conflict with the current state"),
        "store-unavailable": (503, "Job store unavailable"),
        "internal-error": (500, "Internal error"),
    },
    invalid_request="validation-error", internal="internal-error")

# Most specific first: the first class an error is an instance of decides.
DOMAIN_SLUGS: list[tuple[type[Exception], str]] = [
    (PathOutsideRootError, "path-outside-root"),
    (DataSourceError, "source-not-found"),
    (InvalidInputError, "invalid-spec"),
    (UnknownJobError, "job-not-found"),
    (JobConflictError, "conflict"),
    (PoseError, "internal-error"),
]


def not_authenticated(detail: str) -> RequestProblem:
    """The 401 answer of a request without the right bearer token."""
    return RequestProblem("not-authenticated", detail, headers={"WWW-Authenticate": "Bearer"})


def _store_down(err: Exception) -> Answer:
    log.warning("Redis unavailable: %s", err)
    return Answer("store-unavailable", "Redis is not reachable; nothing was changed, retry later.",
                  headers={"Retry-After": "5"})


MAPPERS: list[tuple[type[Exception], Mapper]] = [
    (PoseError, domain_mapper(DOMAIN_SLUGS, CATALOG)),
    (redis.ConnectionError, _store_down),
    (redis.TimeoutError, _store_down),
]
