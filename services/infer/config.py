"""Settings of the inference service, from ``INFER_*`` variables.

Every field has a default, so ``uvicorn services.infer.app:app`` starts from a
bare environment with the in-repo default model.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

REPO = Path(__file__).resolve().parents[2]
DEFAULT_MODEL_DIR = REPO / "models" / "default"


class Settings(BaseSettings):
    """One set of settings for ``services.infer.app``."""

    model_config = SettingsConfigDict(env_prefix="INFER_", extra="ignore")

    model_dir: Path = Field(DEFAULT_MODEL_DIR, description="Folder holding model.onnx and model.json.")
    max_upload_bytes: int = Field(
        10 * 1024 * 1024, ge=1024,
        description="Largest request body (the whole multipart body, in bytes); counted while it "
                    "arrives, larger ones are answered 413.")
    max_pixels: int = Field(
        40_000_000, ge=64,
        description="Largest width * height of an upload, read from its header before decoding (422).")
    min_side: int = Field(8, ge=1, description="Smallest accepted width and height in px (422).")
    intra_op_threads: int = Field(
        0, ge=0, description="onnxruntime threads inside one operator; 0 lets onnxruntime choose.")
    inter_op_threads: int = Field(
        1, ge=0, description="onnxruntime threads across operators (only used by a parallel graph).")
    max_concurrent_inferences: int = Field(
        0, ge=0, description="Requests decoding or in the model at once (threadpool slots); "
                             "0 means one per CPU core.")


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's Settings, read from the environment once."""
    return Settings()
