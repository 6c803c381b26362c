"""The inference API: ``POST /estimate`` over one onnxruntime session.

Run it with ``mocap-infer`` or ``uvicorn services.infer.app:app`` (settings:
``INFER_*``, see ``config.py``). The model is loaded in the lifespan, not at
import, so that importing this module (for the OpenAPI document, say) needs
no model. A model whose card does not match its graph stops the start-up:
uvicorn exits non-zero after logging ``refusing to start: <what is wrong>``.

The routes are in ``routes``, the answer schemas in ``schemas``, the upload
reader in ``uploads`` and the problem types in ``problems``.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import anyio
from fastapi import FastAPI
from prometheus_client import Histogram

from services.common.app import build_app
from services.common.metrics import HttpMetrics
from services.infer.admission import Admission
from services.infer.config import Settings, get_settings
from services.infer.model import load_model
from services.infer.problems import CATALOG, MAPPERS
from services.infer.routes import router
from shared.errors import ModelCardError

log = logging.getLogger("services.infer")

DESCRIPTION = ("3D human pose estimation from one person crop (Rogez & Schmid 2016): "
               "top-k pose-class hypotheses with 3D (mm) and 2D (px) joints.")


class InferMetrics(HttpMetrics):
    """The HTTP metrics (prefix ``infer``) and the time spent in the graph."""

    def __init__(self) -> None:
        super().__init__("infer", buckets=(0.002, 0.005, 0.01, 0.015, 0.02, 0.03, 0.05, 0.1, 0.2, 0.5, 1, 2, 5))
        self.model_latency = Histogram("infer_model_duration_seconds", "Time in the onnxruntime graph.",
                                       registry=self.registry,
                                       buckets=(0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1))


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: Settings = app.state.settings
    app.state.limiter = anyio.CapacityLimiter(settings.inferences_per_worker())
    app.state.admission = Admission(settings.max_upload_bytes_in_flight, settings.max_decode_pixels_in_flight)
    try:
        app.state.model = await anyio.to_thread.run_sync(
            load_model, settings.model_dir, settings.threads_per_worker(), settings.inter_op_threads,
            settings.execution_mode, settings.allow_spinning)
    except ModelCardError as err:
        log.error("refusing to start: %s", err)
        raise
    log.info("loaded model %s %s from %s", app.state.model.card["id"], app.state.model.card["version"],
             settings.model_dir)
    yield
    app.state.model = None


def create_app(settings: Settings | None = None) -> FastAPI:
    """A new inference app; its Settings are read and its model loads when it starts (lifespan)."""
    app = build_app(title="infer", description=DESCRIPTION, router=router, metrics=InferMetrics(),
                    settings=settings, get_settings=get_settings, lifespan=lifespan,
                    catalog=CATALOG, mappers=MAPPERS)
    app.state.model = None
    return app


app = create_app()
