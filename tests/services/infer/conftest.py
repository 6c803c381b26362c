"""Fixtures of the infer tests: the fixture model on disk and a real server over it."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest

from scripts.fixture_model import build_model_dir
from tests.services.infer.support import MAX_PIXELS, MAX_UPLOAD_BYTES
from tests.support import uvicorn_server


@pytest.fixture(scope="session")
def model_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A model folder (model.onnx + model.json) of the 20-class fixture model."""
    return build_model_dir(tmp_path_factory.mktemp("infer-model"))


@pytest.fixture(scope="session")
def server(model_dir: Path) -> str:
    """Base URL of ``uvicorn services.infer.app:app`` over the fixture model (small limits)."""
    env = {"INFER_MODEL_DIR": str(model_dir), "INFER_MAX_UPLOAD_BYTES": str(MAX_UPLOAD_BYTES),
           "INFER_MAX_PIXELS": str(MAX_PIXELS), "INFER_INTRA_OP_THREADS": "1"}
    with uvicorn_server("services.infer.app:app", env, ready_path="/readyz") as base:
        yield base


@pytest.fixture
def client(server: str) -> httpx.Client:
    with httpx.Client(base_url=server, timeout=30.0) as c:
        yield c
