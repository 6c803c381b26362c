"""The routes of the inference API: ``POST /estimate`` and its picture, health, the card, metrics.

The parameters are checked here, once: the query bounds by FastAPI, ``k``
against the model's top_k by ``checked_k`` before the upload is read (a bad k
costs nothing). The pipeline below (``services.infer.model``) trusts them. CPU
work (decoding, the graph, drawing) runs in worker threads, at most
``max_concurrent_inferences`` at once, never on the event loop.
"""

from __future__ import annotations

import functools
import time
from typing import Annotated, Any

import anyio
import cv2
from fastapi import APIRouter, Depends, Query, Request, Response

from services.common.app import app_settings
from services.common.problems import RequestProblem, problem_responses
from services.common.redact import public_view
from services.infer.config import Settings
from services.infer.decoding import decoded_pixels
from services.infer.model import Estimate, PoseModel, estimate_upload, render_estimate
from services.infer.problems import CATALOG, UPLOAD_PROBLEMS, with_instance
from services.infer.schemas import EXAMPLE_ESTIMATE, EstimateResponse, Status, estimate_body
from services.infer.uploads import read_image_part
from shared.modelcard import MAX_TOP_K

#: A larger pad leaves a person under 22 px of the 220 crop; it also keeps the geometry finite.
MAX_PAD = 10.0


async def get_model(request: Request) -> PoseModel:  # async: no threadpool hop (app_settings)
    model = getattr(request.app.state, "model", None)
    if model is None:
        raise RequestProblem("model-not-loaded", "the model is not loaded")
    return model


ModelDep = Annotated[PoseModel, Depends(get_model)]
SettingsDep = Annotated[Settings, Depends(app_settings)]
KQuery = Annotated[int, Query(ge=1, le=MAX_TOP_K, description=(
    f"How many hypotheses to answer, 1..{MAX_TOP_K}, and at most the model card's top_k."))]
PadQuery = Annotated[float, Query(ge=1.0, le=MAX_PAD, allow_inf_nan=False, description=(
    "Enlarge the letterbox square (side max(width, height)) by this factor; 1.4 suits a tight "
    f"detector box. At most {MAX_PAD}."))]


async def checked_k(model: ModelDep, k: KQuery = 5) -> int:
    """``k``, once checked against the loaded model's top_k (422 invalid-input beyond it)."""
    model.check_k(k)
    return k


CheckedK = Annotated[int, Depends(checked_k)]

UPLOAD_BODY = {"requestBody": {"required": True, "content": {"multipart/form-data": {
    "schema": {"type": "object", "required": ["image"], "properties": {"image": {
        "type": "string", "format": "binary",
        "description": "A JPEG or PNG person crop of any size (at least 8 px a side)."}}},
    "encoding": {"image": {"contentType": "image/jpeg, image/png"}},
}}}}


def _not_loaded(path: str) -> dict:
    return problem_responses(examples={503: [CATALOG.example("model-not-loaded", "the model is not loaded",
                                                             path)]})


router = APIRouter()


async def _estimate(request: Request, model: PoseModel, settings: Settings, k: int, pad: float) -> Estimate:
    """Read, decode and estimate one upload, within the admission budgets (503 busy beyond them)."""
    admission = request.app.state.admission
    declared = request.headers.get("content-length", "")
    reserve = min(int(declared), settings.max_upload_bytes) if declared.isdigit() else settings.max_upload_bytes
    with admission.bytes.hold(reserve):
        data, content_type = await read_image_part(request, settings.max_upload_bytes)
        pixels = decoded_pixels(data, content_type, max_pixels=settings.max_pixels, min_side=settings.min_side,
                                max_png_pixels=settings.max_png_pixels, decode_side=settings.decode_side)
        with admission.pixels.hold(pixels):
            run = functools.partial(estimate_upload, model, data, content_type, k=k, pad=pad,
                                    max_pixels=settings.max_pixels, min_side=settings.min_side,
                                    max_png_pixels=settings.max_png_pixels, decode_side=settings.decode_side)
            estimate = await anyio.to_thread.run_sync(run, limiter=request.app.state.limiter)
    request.app.state.metrics.model_latency.observe(estimate.model_ms / 1e3)
    return estimate


@router.post("/estimate", operation_id="estimate", response_model=EstimateResponse,
             summary="Top-k 3D and 2D pose hypotheses for a person crop",
             responses={200: {"content": {"application/json": {"example": EXAMPLE_ESTIMATE}}},
                        **problem_responses(examples=UPLOAD_PROBLEMS)},
             openapi_extra=UPLOAD_BODY)
async def estimate(request: Request, model: ModelDep, settings: SettingsDep, k: CheckedK,
                   pad: PadQuery = 1.0) -> dict[str, Any]:
    """Letterbox the uploaded crop to a square around its centre (side max(w, h) * pad),
    resize it to 220, run the model; 2D poses come back in the uploaded image's pixels, in its
    display frame (a JPEG's EXIF Orientation applied, as browsers show it)."""
    start = time.perf_counter()
    result = await _estimate(request, model, settings, k, pad)
    return estimate_body(result, model.card, (time.perf_counter() - start) * 1e3)


@router.post("/estimate/render", operation_id="estimate_render", response_class=Response,
             summary="The answer of /estimate as a picture (PNG)",
             responses={200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}},
                              "description": "The top-1 2D skeleton on the image, beside front and side "
                                             "views of the top-3 3D hypotheses."},
                        **problem_responses(examples=with_instance(UPLOAD_PROBLEMS, "/estimate/render"))},
             openapi_extra=UPLOAD_BODY)
async def estimate_render(request: Request, model: ModelDep, settings: SettingsDep, k: CheckedK,
                          pad: PadQuery = 1.0) -> Response:
    result = await _estimate(request, model, settings, k, pad)
    picture = await anyio.to_thread.run_sync(render_estimate, result, limiter=request.app.state.limiter)
    ok, png = cv2.imencode(".png", picture)
    assert ok, "PNG encoding of a uint8 BGR picture cannot fail"
    return Response(png.tobytes(), media_type="image/png")


@router.head("/healthz", include_in_schema=False)
@router.get("/healthz", operation_id="healthz", response_model=Status, summary="The process is up")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.head("/readyz", include_in_schema=False)
@router.get("/readyz", operation_id="readyz", response_model=Status, summary="The model is loaded",
            responses=_not_loaded("/readyz"))
async def readyz(model: ModelDep) -> dict[str, str]:
    return {"status": "ready"}


@router.get("/model", operation_id="model_card", response_model=dict[str, Any], summary="The model card",
            responses=_not_loaded("/model"))
async def model_card(model: ModelDep) -> dict[str, Any]:
    """The model card (model.json) of the loaded model, as checked against its graph; command lines are
    left out and host paths cut to their last component."""
    return public_view(model.card)


@router.get("/metrics", operation_id="metrics", response_class=Response, summary="Prometheus metrics",
            responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}},
                             "description": "Prometheus text exposition format."}})
async def metrics(request: Request) -> Response:
    return request.app.state.metrics.response()
