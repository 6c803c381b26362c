"""``mocap-synth-api`` (``uvicorn services.synth.api:app``): the synthesis job API.

POST /synthesize submits a job (202 + status URL), GET /synthesize/{id} reports it, GET /synthesize
lists recent jobs, DELETE /synthesize/{id} cancels it. Routes are thin: the work is in ``jobs``;
errors become problem+json in ``problems`` (``services.common.problems``). Settings are read when
the app starts, so a missing SYNTH_DATA_ROOT or SYNTH_OUTPUT_ROOT stops start-up (while the module
still imports, e.g. to dump the OpenAPI document).
"""

from __future__ import annotations

import hmac
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Annotated

import redis
from fastapi import APIRouter, Depends, FastAPI, Request, Response
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import CONTENT_TYPE_LATEST, Counter
from redis.backoff import ExponentialBackoff
from redis.retry import Retry

from services.common.app import app_settings, build_app
from services.common.metrics import HttpMetrics
from services.common.problems import problem_responses
from services.synth import jobs
from services.synth.config import Settings, get_settings
from services.synth.problems import CATALOG, MAPPERS, not_authenticated
from services.synth.schemas import JobList, JobState, JobStatus, SubmitResponse, SynthesisSpec

_bearer = HTTPBearer(auto_error=False)


class SynthMetrics(HttpMetrics):
    """The HTTP metrics (prefix ``synth_http``) and the job counters."""

    def __init__(self) -> None:
        super().__init__("synth_http")
        self.submitted = Counter("synth_jobs_submitted", "Synthesis jobs accepted.", registry=self.registry)
        self.cancelled = Counter("synth_jobs_cancelled", "Synthesis jobs cancelled.", registry=self.registry)


def get_redis(request: Request) -> redis.Redis:
    return request.app.state.redis


SettingsDep = Annotated[Settings, Depends(app_settings)]
RedisDep = Annotated[redis.Redis, Depends(get_redis)]


def require_token(settings: SettingsDep,
                  credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> None:
    """With SYNTH_API_TOKEN set, the request needs ``Authorization: Bearer <token>``."""
    if settings.api_token is None:
        return
    expected = settings.api_token.get_secret_value().encode()
    if credentials is None:
        raise not_authenticated("this endpoint needs 'Authorization: Bearer <token>'")
    if not hmac.compare_digest(credentials.credentials.encode(), expected):
        raise not_authenticated("the bearer token is not valid")


Authorized = Depends(require_token)

router = APIRouter()


@router.post("/synthesize", status_code=202, operation_id="submit_synthesis", response_model=SubmitResponse,
             dependencies=[Authorized], responses=problem_responses(401, 409, 422, 503),
             summary="Submit a synthesis job")
def submit_synthesis(spec: SynthesisSpec, request: Request, response: Response, settings: SettingsDep,
                     conn: RedisDep) -> SubmitResponse:
    job_id = jobs.submit_job(conn, settings, spec)
    request.app.state.metrics.submitted.inc()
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
def cancel_synthesis(job_id: str, request: Request, settings: SettingsDep, conn: RedisDep) -> JobStatus:
    status, cancelled_now = jobs.cancel_job(conn, settings, job_id)
    if cancelled_now:
        request.app.state.metrics.cancelled.inc()
    return status


@router.head("/healthz", include_in_schema=False)
@router.get("/healthz", operation_id="healthz",
            summary="The process is up (answered on the event loop; Redis is not asked)")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.head("/readyz", include_in_schema=False)
@router.get("/readyz", operation_id="readyz", summary="Redis is reachable", responses=problem_responses(503))
def readyz(request: Request, conn: RedisDep) -> Response:
    try:
        conn.ping()
    except redis.RedisError as e:
        return CATALOG.response(request, "store-unavailable", f"Redis is not reachable: {e}")
    return JSONResponse({"status": "ready"})


@router.get("/metrics", operation_id="metrics", summary="Prometheus metrics",
            response_class=Response, responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}})
def metrics(request: Request) -> Response:
    return request.app.state.metrics.response()


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    # A blip is retried once; an outage or a stall gives its 503 within about
    # twice SYNTH_REDIS_TIMEOUT_S (redis-py's default retries for about 5 s).
    timeout = app.state.settings.redis_timeout_s
    app.state.redis = redis.Redis.from_url(
        app.state.settings.redis_url, socket_connect_timeout=timeout, socket_timeout=timeout,
        retry=Retry(ExponentialBackoff(cap=0.2, base=0.05), 1))
    yield
    app.state.redis.close()


def create_app(settings: Settings | None = None) -> FastAPI:
    """The FastAPI app; ``settings`` default to the environment, read at start-up."""
    return build_app(title="MoCap-guided synthesis jobs", description="", router=router, metrics=SynthMetrics(),
                     settings=settings, get_settings=get_settings, lifespan=lifespan,
                     catalog=CATALOG, mappers=MAPPERS)


app = create_app()
