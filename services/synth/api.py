"""``uvicorn services.synth.api:app``: the synthesis job API.

POST /synthesize submits a job (202 + status URL), GET /synthesize/{id}
reports it, GET /synthesize lists recent jobs, DELETE /synthesize/{id}
cancels it. Routes are thin: the work is in ``jobs``; errors become
problem+json in ``problems``. Settings are read when the app starts, so a
missing SYNTH_DATA_ROOT or SYNTH_OUTPUT_ROOT stops start-up (while the module
still imports, e.g. to dump the OpenAPI document).
"""

from __future__ import annotations

import hmac
import time
from contextlib import asynccontextmanager
from typing import Annotated

import redis
from fastapi import APIRouter, Depends, FastAPI, Request, Response
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import CONTENT_TYPE_LATEST, Counter, Histogram, generate_latest
from redis.backoff import ExponentialBackoff
from redis.retry import Retry

import shared
from services.synth import jobs
from services.synth.config import Settings, get_settings
from services.synth.problems import NotAuthenticatedError, install_problem_handlers, problem_response, \
    problem_responses
from services.synth.schemas import JobList, JobState, JobStatus, SubmitResponse, SynthesisSpec

SUBMITTED = Counter("synth_jobs_submitted_total", "Synthesis jobs accepted.")
CANCELLED = Counter("synth_jobs_cancelled_total", "Synthesis jobs cancelled.")
REQUESTS = Counter("synth_http_requests_total", "HTTP requests answered.", ["method", "route", "status"])
LATENCY = Histogram("synth_http_request_seconds", "HTTP request latency.", ["route"])

_bearer = HTTPBearer(auto_error=False)


def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_redis(request: Request) -> redis.Redis:
    return request.app.state.redis


SettingsDep = Annotated[Settings, Depends(get_app_settings)]
RedisDep = Annotated[redis.Redis, Depends(get_redis)]


def require_token(settings: SettingsDep,
                  credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> None:
    """With SYNTH_API_TOKEN set, the request needs ``Authorization: Bearer <token>``."""
    if settings.api_token is None:
        return
    expected = settings.api_token.get_secret_value().encode()
    if credentials is None:
        raise NotAuthenticatedError("this endpoint needs 'Authorization: Bearer <token>'")
    if not hmac.compare_digest(credentials.credentials.encode(), expected):
        raise NotAuthenticatedError("the bearer token is not valid")


Authorized = Depends(require_token)

router = APIRouter()


@router.post("/synthesize", status_code=202, operation_id="submit_synthesis", response_model=SubmitResponse,
             dependencies=[Authorized], responses=problem_responses(401, 409, 422, 503),
             summary="Submit a synthesis job")
def submit_synthesis(spec: SynthesisSpec, request: Request, response: Response, settings: SettingsDep,
                     conn: RedisDep) -> SubmitResponse:
    job_id = jobs.submit_job(conn, settings, spec)
    SUBMITTED.inc()
    url = str(request.url_for("get_synthesis", job_id=job_id))
    response.headers["Location"] = url
    return SubmitResponse(job_id=job_id, state=JobState.queued, status_url=url,
                          total_images=spec.total_images, num_chunks=spec.num_chunks)


@router.get("/synthesize", operation_id="list_syntheses", response_model=JobList,
            responses=problem_responses(503), summary="List recent jobs, newest first")
def list_syntheses(settings: SettingsDep, conn: RedisDep) -> JobList:
    return JobList(jobs=jobs.list_jobs(conn, settings))


@router.get("/synthesize/{job_id}", operation_id="get_synthesis", response_model=JobStatus,
            responses=problem_responses(404, 503), summary="State, progress, shards and errors of a job")
def get_synthesis(job_id: str, conn: RedisDep) -> JobStatus:
    return jobs.get_status(conn, job_id)


@router.delete("/synthesize/{job_id}", status_code=202, operation_id="cancel_synthesis",
               response_model=JobStatus, dependencies=[Authorized], responses=problem_responses(401, 404, 409, 503),
               summary="Cancel a job: queued chunks are dropped, running chunks finish their shard")
def cancel_synthesis(job_id: str, settings: SettingsDep, conn: RedisDep) -> JobStatus:
    status = jobs.cancel_job(conn, settings, job_id)
    CANCELLED.inc()
    return status


@router.get("/healthz", operation_id="healthz", summary="The process is up")
def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/readyz", operation_id="readyz", summary="Redis is reachable", responses=problem_responses(503))
def readyz(conn: RedisDep) -> Response:
    try:
        conn.ping()
    except redis.RedisError as e:
        return problem_response(503, "Not ready", f"Redis is not reachable: {e}", "store-unavailable")
    return JSONResponse({"status": "ready"})


@router.get("/metrics", operation_id="metrics", summary="Prometheus metrics",
            response_class=Response, responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}})
def metrics() -> Response:
    return Response(generate_latest(), media_type=CONTENT_TYPE_LATEST)


def create_app(settings: Settings | None = None) -> FastAPI:
    """The FastAPI app; ``settings`` default to the environment, read at start-up."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.settings = settings or get_settings()
        # A blip is retried briefly; an outage gives its 503 within a second
        # (redis-py's default retries for about 5 s).
        app.state.redis = redis.Redis.from_url(
            app.state.settings.redis_url, socket_connect_timeout=2, socket_timeout=10,
            retry=Retry(ExponentialBackoff(cap=0.5, base=0.05), 2))
        yield
        app.state.redis.close()

    app = FastAPI(title="MoCap-guided synthesis jobs", version=shared.__version__, lifespan=lifespan)
    install_problem_handlers(app)
    app.include_router(router)

    @app.middleware("http")
    async def count_requests(request: Request, call_next):
        t0 = time.perf_counter()
        response = await call_next(request)
        route = getattr(request.scope.get("route"), "path", "unmatched")
        REQUESTS.labels(request.method, route, str(response.status_code)).inc()
        LATENCY.labels(route).observe(time.perf_counter() - t0)
        return response

    return app


app = create_app()
