"""The inference API: ``POST /estimate`` over one onnxruntime session.

Run it with ``uvicorn services.infer.app:app`` (settings: ``INFER_*``, see
``config.py``). The model is loaded in the lifespan, not at import, so that
importing this module (for the OpenAPI document, say) needs no model. A model
whose card does not match its graph stops the start-up: uvicorn exits
non-zero after logging ``refusing to start: <what is wrong>``.

Uploads are read by the route itself, not by FastAPI's form machinery: the
body is counted while it arrives and refused with 413 as soon as it passes
``INFER_MAX_UPLOAD_BYTES`` (or at once, when its Content-Length says so),
and only then parsed as multipart. CPU work (decoding, the graph) runs in
worker threads, at most ``max_concurrent_inferences`` at once, never on the
event loop.
"""

from __future__ import annotations

import functools
import logging
import os
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Annotated, Any, Literal

import anyio
import cv2
from fastapi import APIRouter, Depends, FastAPI, Query, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Histogram, generate_latest
from pydantic import BaseModel, Field
from python_multipart.exceptions import FormParserError
from starlette.datastructures import Headers, UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from services.infer import __version__
from services.infer.config import Settings
from services.infer.model import Estimate, PoseModel, estimate_upload, load_model, render_estimate
from services.infer.problems import (
    RequestProblem, add_problem_schema, install_problem_handlers, problem_example, problem_responses,
)
from shared.errors import ModelCardError
from shared.modelcard import MAX_TOP_K
from shared.skeleton import JOINTS, NUM_JOINTS

log = logging.getLogger("services.infer")

UNITS = {"pose_3d": "mm, camera frame, torso-centred", "pose_2d": "px, input image"}
#: A larger pad leaves a person under 22 px of the 220 crop; it also keeps the geometry finite.
MAX_PAD = 10.0


# --- answer schemas (field order is the order of docs/design.md) ---------------------------------

Point3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Point2 = Annotated[list[float], Field(min_length=2, max_length=2)]


class ModelInfo(BaseModel):
    id: str
    version: str
    num_classes: int = Field(description="K, the number of pose classes.")


class Hypothesis(BaseModel):
    rank: int = Field(ge=1, description="1 for the best hypothesis.")
    class_id: int = Field(description="The pose class (-1 for a regression head).")
    score: float = Field(ge=0.0, le=1.0, description="Softmax probability of the class.")
    pose_3d: list[Point3] = Field(min_length=NUM_JOINTS, max_length=NUM_JOINTS,
                                  description="14 joints (x, y, z) in mm, camera frame, torso-centred.")
    pose_2d: list[Point2] = Field(min_length=NUM_JOINTS, max_length=NUM_JOINTS,
                                  description="14 joints (u, v) in px of the uploaded image.")


class Units(BaseModel):
    pose_3d: Literal["mm, camera frame, torso-centred"]
    pose_2d: Literal["px, input image"]


class TimingMs(BaseModel):
    decode: float = Field(description="Validating and decoding the image.")
    model: float = Field(description="The onnxruntime graph.")
    total: float = Field(description="From the start of the request to the answer, upload included.")


class EstimateResponse(BaseModel):
    model: ModelInfo
    joints: list[str] = Field(min_length=NUM_JOINTS, max_length=NUM_JOINTS, description="LSP-14 joint order.")
    image_size: list[int] = Field(min_length=2, max_length=2, description="[width, height] in px.")
    hypotheses: list[Hypothesis] = Field(description="Sorted by score, best first.")
    units: Units
    timing_ms: TimingMs


class Status(BaseModel):
    status: str


# A real answer (k=2) of the test fixture model to its example_crop() as PNG
# (tests/fixtures/infer/make_model.py); tests/services/infer/test_app.py reproduces it.
EXAMPLE_ESTIMATE: dict[str, Any] = {
    "model": {"id": "fixture-mean-colour", "version": "0.0.1", "num_classes": 20},
    "joints": list(JOINTS),
    "image_size": [160, 240],
    "hypotheses": [
        {"rank": 1, "class_id": 14, "score": 0.11923523247241974,
         "pose_3d": [
             [-55.736, 1081.159, 59.784], [-133.526, 616.218, 168.766], [-22.959, 245.333, 79.597],
             [85.288, 252.473, -121.192], [110.534, 678.297, -157.994], [31.296, 1064.957, -49.972],
             [-212.214, 243.78, 180.099], [-140.421, -1.51, 181.364], [-72.427, -278.655, 142.04],
             [10.097, -219.152, -100.445], [142.99, 45.917, -156.169], [104.307, 288.168, -244.265],
             [31.952, -304.733, -47.273], [18.41, -476.762, -27.185],
         ],
         "pose_2d": [
             [73.92, 237.945], [65.433, 187.224], [77.495, 146.764], [89.304, 147.543],
             [92.058, 193.996], [83.414, 236.177], [56.849, 146.594], [64.681, 119.835],
             [72.099, 89.601], [81.102, 96.093], [95.599, 125.009], [91.379, 151.436],
             [83.486, 86.756], [82.008, 67.99],
         ]},
        {"rank": 2, "class_id": 12, "score": 0.09137716889381409,
         "pose_3d": [
             [-81.28, 1064.798, 16.968], [-63.42, 580.558, 11.1], [-81.927, 233.565, 0.78],
             [79.589, 223.946, 1.068], [6.993, 586.501, 70.922], [168.507, 1106.825, 35.906],
             [-208.457, 280.601, -97.673], [-289.392, -14.483, -77.353], [-184.621, -241.394, -57.774],
             [186.958, -216.118, 55.926], [256.211, 20.551, 116.678], [278.239, 293.462, -11.252],
             [-14.925, -303.126, -3.985], [-16.004, -600.028, -71.569],
         ],
         "pose_2d": [
             [71.133, 236.16], [73.082, 183.334], [71.062, 145.48], [88.682, 144.431],
             [80.763, 183.982], [98.383, 240.745], [57.259, 150.611], [48.43, 118.42],
             [59.86, 93.666], [100.395, 96.424], [107.95, 122.242], [110.353, 152.014],
             [78.372, 86.932], [78.254, 54.542],
         ]},
    ],
    "units": UNITS,
    "timing_ms": {"decode": 1.43, "model": 0.833, "total": 5.476},
}


def estimate_body(estimate: Estimate, card: dict, total_ms: float) -> dict[str, Any]:
    """The answer (docs/design.md) of one estimate (3D rounded to 0.001 mm, 2D to 0.001 px)."""
    poses_3d = estimate.poses_3d.astype(float).round(3).tolist()
    poses_2d = estimate.poses_2d.round(3).tolist()
    hypotheses = [
        {"rank": rank, "class_id": int(class_id), "score": float(score),
         "pose_3d": poses_3d[rank - 1], "pose_2d": poses_2d[rank - 1]}
        for rank, (class_id, score) in enumerate(zip(estimate.class_ids.tolist(), estimate.scores.tolist()), 1)
    ]
    return {
        "model": {"id": card["id"], "version": card["version"], "num_classes": card["num_classes"]},
        "joints": list(card["joints"]),
        "image_size": list(estimate.image_size),
        "hypotheses": hypotheses,
        "units": UNITS,
        "timing_ms": {"decode": round(estimate.decode_ms, 3), "model": round(estimate.model_ms, 3),
                      "total": round(total_ms, 3)},
    }


# --- uploads --------------------------------------------------------------------------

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
    return RequestProblem("upload_too_large", f"the request body is over the limit of {max_bytes} bytes "
                                              f"({what})", limit_bytes=max_bytes)


async def read_image_part(request: Request, max_bytes: int) -> tuple[bytes, str | None]:
    """The bytes and declared Content-Type of the multipart field ``image``.

    Raises RequestProblem: 413 over max_bytes (whole body), 415 for a body
    that is not multipart/form-data, 422 for a malformed body or a missing
    (or non-file) ``image`` field.
    """
    content_type = request.headers.get("content-type", "")
    if content_type.split(";", 1)[0].strip().lower() != "multipart/form-data":
        raise RequestProblem("not_multipart", f"the body is {content_type or 'untyped'}; send "
                                              "multipart/form-data with the image in the field 'image'",
                             content_type=content_type)
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > max_bytes:
        raise _too_large(max_bytes, f"Content-Length is {declared}")
    parser = _InMemoryMultiPartParser(request.headers, _bounded(request.stream(), max_bytes), max_bytes)
    try:
        form = await parser.parse()
    except (MultiPartException, FormParserError) as err:
        raise RequestProblem("bad_multipart", f"the multipart body cannot be parsed: {err}") from err
    try:
        part = form.get("image")
        if part is None:
            raise RequestProblem("missing_image", "the multipart body has no field 'image'",
                                 fields=sorted(form.keys()))
        if not isinstance(part, UploadFile):
            raise RequestProblem("missing_image", "the field 'image' must be a file part (with a filename)")
        return await part.read(), part.content_type
    finally:
        await form.close()


# --- metrics --------------------------------------------------------------------------

class Metrics:
    """The Prometheus metrics of one app (its own registry)."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter("infer_requests", "HTTP requests answered, by method, route and status.",
                                ["method", "route", "status"], registry=self.registry)
        self.errors = Counter("infer_errors", "Error answers (status >= 400), by route and status.",
                              ["route", "status"], registry=self.registry)
        self.latency = Histogram("infer_request_duration_seconds", "Time to answer a request, by route.",
                                 ["route"], registry=self.registry,
                                 buckets=(0.002, 0.005, 0.01, 0.015, 0.02, 0.03, 0.05, 0.1, 0.2, 0.5, 1, 2, 5))
        self.model_latency = Histogram("infer_model_duration_seconds", "Time in the onnxruntime graph.",
                                       registry=self.registry,
                                       buckets=(0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1))


class MetricsMiddleware:
    """Pure ASGI middleware counting every HTTP answer and its latency."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_counting(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_counting)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.requests.labels(scope["method"], route, str(status)).inc()
            self.metrics.latency.labels(route).observe(time.perf_counter() - start)
            if status >= 400:
                self.metrics.errors.labels(route, str(status)).inc()


# --- routes ---------------------------------------------------------------------------

def get_model(request: Request) -> PoseModel:
    model = getattr(request.app.state, "model", None)
    if model is None:
        raise RequestProblem("model_not_loaded", "the model is not loaded")
    return model


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


ModelDep = Annotated[PoseModel, Depends(get_model)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
KQuery = Annotated[int, Query(ge=1, le=MAX_TOP_K, description=(
    f"How many hypotheses to answer, 1..{MAX_TOP_K}, and at most the model card's top_k."))]
PadQuery = Annotated[float, Query(ge=1.0, le=MAX_PAD, description=(
    "Enlarge the letterbox square (side max(width, height)) by this factor; 1.4 suits a tight "
    f"detector box. At most {MAX_PAD}."))]

UPLOAD_BODY = {"requestBody": {"required": True, "content": {"multipart/form-data": {
    "schema": {"type": "object", "required": ["image"], "properties": {"image": {
        "type": "string", "format": "binary",
        "description": "A JPEG or PNG person crop of any size (at least 8 px a side)."}}},
    "encoding": {"image": {"contentType": "image/jpeg, image/png"}},
}}}}

_E, _R = "/estimate", "/estimate/render"
UPLOAD_PROBLEMS = {
    413: [problem_example("upload_too_large", "the request body is over the limit of 10485760 bytes "
                          "(Content-Length is 12000000)", _E, limit_bytes=10485760)],
    415: [problem_example("unsupported_type", "content type 'text/plain' is not an accepted image type; "
                          "send image/jpeg or image/png", _E, content_type="text/plain"),
          problem_example("not_multipart", "the body is application/json; send multipart/form-data with "
                          "the image in the field 'image'", _E, content_type="application/json")],
    422: [problem_example("too_small", "the image is 1x1 px; at least 8 px a side is needed", _E,
                          width=1, height=1, min_side=8),
          problem_example("invalid_parameters", "query.k: Input should be less than or equal to 50", _E,
                          errors=[{"loc": ["query", "k"], "msg": "Input should be less than or equal to 50",
                                   "type": "less_than_equal"}]),
          problem_example("missing_image", "the multipart body has no field 'image'", _E, fields=[])],
    503: [problem_example("model_not_loaded", "the model is not loaded", _E)],
}

router = APIRouter()


async def _estimate(request: Request, model: PoseModel, settings: Settings, k: int, pad: float,
                    limiter: anyio.CapacityLimiter) -> Estimate:
    model.check_k(k)
    data, content_type = await read_image_part(request, settings.max_upload_bytes)
    run = functools.partial(estimate_upload, model, data, content_type, k=k, pad=pad,
                            max_pixels=settings.max_pixels, min_side=settings.min_side)
    estimate = await anyio.to_thread.run_sync(run, limiter=limiter)
    request.app.state.metrics.model_latency.observe(estimate.model_ms / 1e3)
    return estimate


@router.post("/estimate", operation_id="estimate", response_model=EstimateResponse,
             summary="Top-k 3D and 2D pose hypotheses for a person crop",
             responses={200: {"content": {"application/json": {"example": EXAMPLE_ESTIMATE}}},
                        **problem_responses(UPLOAD_PROBLEMS)},
             openapi_extra=UPLOAD_BODY)
async def estimate(request: Request, model: ModelDep, settings: SettingsDep, k: KQuery = 5,
                   pad: PadQuery = 1.0) -> dict[str, Any]:
    """Letterbox the uploaded crop to a square around its centre (side max(w, h) * pad),
    resize it to 220, run the model; 2D poses come back in the uploaded image's pixels."""
    start = time.perf_counter()
    result = await _estimate(request, model, settings, k, pad, request.app.state.limiter)
    return estimate_body(result, model.card, (time.perf_counter() - start) * 1e3)


@router.post("/estimate/render", operation_id="estimate_render", response_class=Response,
             summary="The answer of /estimate as a picture (PNG)",
             responses={200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}},
                              "description": "The top-1 2D skeleton on the image, beside front and side "
                                             "views of the top-3 3D hypotheses."},
                        **problem_responses({s: [{**e, "instance": _R} for e in v]
                                             for s, v in UPLOAD_PROBLEMS.items()})},
             openapi_extra=UPLOAD_BODY)
async def estimate_render(request: Request, model: ModelDep, settings: SettingsDep, k: KQuery = 5,
                          pad: PadQuery = 1.0) -> Response:
    result = await _estimate(request, model, settings, k, pad, request.app.state.limiter)
    picture = await anyio.to_thread.run_sync(render_estimate, result, limiter=request.app.state.limiter)
    ok, png = cv2.imencode(".png", picture)
    assert ok, "PNG encoding of a uint8 BGR picture cannot fail"
    return Response(png.tobytes(), media_type="image/png")


@router.get("/healthz", operation_id="healthz", response_model=Status, summary="The process is up")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/readyz", operation_id="readyz", response_model=Status, summary="The model is loaded",
            responses=problem_responses({503: [problem_example("model_not_loaded", "the model is not loaded",
                                                               "/readyz")]}))
async def readyz(model: ModelDep) -> dict[str, str]:
    return {"status": "ready"}


@router.get("/model", operation_id="model_card", response_model=dict[str, Any], summary="The model card",
            responses=problem_responses({503: [problem_example("model_not_loaded", "the model is not loaded",
                                                               "/model")]}))
async def model_card(model: ModelDep) -> dict[str, Any]:
    """The model card (model.json) of the loaded model, as checked against its graph."""
    return model.card


@router.get("/metrics", operation_id="metrics", response_class=Response, summary="Prometheus metrics",
            responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}},
                             "description": "Prometheus text exposition format."}})
async def metrics(request: Request) -> Response:
    return Response(generate_latest(request.app.state.metrics.registry), media_type=CONTENT_TYPE_LATEST)


# --- the app --------------------------------------------------------------------------

@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: Settings = app.state.settings
    app.state.limiter = anyio.CapacityLimiter(settings.max_concurrent_inferences or os.cpu_count() or 1)
    try:
        app.state.model = await anyio.to_thread.run_sync(
            load_model, settings.model_dir, settings.intra_op_threads, settings.inter_op_threads)
    except ModelCardError as err:
        log.error("refusing to start: %s", err)
        raise
    log.info("loaded model %s %s from %s", app.state.model.card["id"], app.state.model.card["version"],
             settings.model_dir)
    yield
    app.state.model = None


def create_app(settings: Settings | None = None) -> FastAPI:
    """A new inference app; its model loads when the app starts (lifespan)."""
    settings = settings or Settings()
    app = FastAPI(title="infer", version=__version__, lifespan=lifespan,
                  description="3D human pose estimation from one person crop (Rogez & Schmid 2016): "
                              "top-k pose-class hypotheses with 3D (mm) and 2D (px) joints.")
    app.state.settings = settings
    app.state.model = None
    app.state.metrics = Metrics()
    install_problem_handlers(app)
    app.include_router(router)
    app.add_middleware(MetricsMiddleware, metrics=app.state.metrics)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = add_problem_schema(FastAPI.openapi(app))
        return app.openapi_schema

    app.openapi = openapi
    return app


app = create_app()
