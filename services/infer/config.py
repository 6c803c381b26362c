"""Settings of the inference service, from ``INFER_*`` variables.

Every field has a default, so ``uvicorn services.infer.app:app`` starts from a
bare environment with the in-repo default model.
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Literal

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
        12_000_000, ge=64,
        description="Largest width * height of an upload (a 12 MP photo), read from its header before "
                    "decoding (422).")
    max_png_pixels: int = Field(
        4_000_000, ge=64, description="Largest width * height of a PNG upload, which decodes at full size (422).")
    decode_side: int = Field(
        1024, ge=220, description="A JPEG is decoded at 1/2, 1/4 or 1/8 size while its longer side stays at "
                                  "least this many px.")
    max_upload_bytes_in_flight: int = Field(
        64 * 1024 * 1024, ge=1024, description="Request bodies being received or held at once (bytes); "
                                                "beyond, 503 busy with Retry-After.")
    max_decode_pixels_in_flight: int = Field(
        16_000_000, ge=64, description="Decoded pixels of the uploads being decoded or estimated at once; "
                                       "beyond, 503 busy with Retry-After.")
    min_side: int = Field(8, ge=1, description="Smallest accepted width and height in px (422).")
    workers: int = Field(
        0, ge=0, description="Server processes of ``python -m services.infer``, each with its own session; "
                             "0 means one per CPU core (each then runs one graph at a time on one thread, "
                             "which on a small machine gives more requests/s than threads sharing cores).")
    intra_op_threads: int = Field(
        0, ge=0, description="onnxruntime threads inside one operator, per worker; 0 means the CPU cores "
                             "shared out among the workers (at least 1).")
    inter_op_threads: int = Field(
        1, ge=0, description="onnxruntime threads across operators (only used by the parallel execution mode).")
    execution_mode: Literal["sequential", "parallel"] = Field(
        "sequential", description="onnxruntime's execution mode: run independent branches of the graph one "
                                  "after the other, or at once on the inter-op threads.")
    allow_spinning: bool = Field(
        False, description="Let onnxruntime's idle threads spin for work (lower latency on an otherwise idle "
                           "machine) instead of sleeping (which leaves the cores to the HTTP work).")
    max_concurrent_inferences: int = Field(
        0, ge=0, description="Requests decoding or in the model at once, per worker (threadpool slots); "
                             "0 means the worker's share of the CPU cores (at least 1).")

    def worker_count(self) -> int:
        """The server processes: the setting, or one per CPU core."""
        return self.workers or os.cpu_count() or 1

    # ``python -m services.infer`` sets INFER_WORKERS to the processes it starts, so each knows its share;
    # a process started otherwise (plain ``uvicorn``) with workers 0 counts as the only one.
    def threads_per_worker(self) -> int:
        """The onnxruntime intra-op threads of one worker: the setting, or the cores over the workers."""
        return self.intra_op_threads or cores_per_worker(self.workers or 1)

    def inferences_per_worker(self) -> int:
        """The requests one worker runs at once: the setting, or its share of the cores."""
        return self.max_concurrent_inferences or cores_per_worker(self.workers or 1)


def cores_per_worker(workers: int, cores: int | None = None) -> int:
    """The CPU cores (``os.cpu_count()`` unless given) shared out among ``workers``, at least 1."""
    return max(1, (cores or os.cpu_count() or 1) // workers)

@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's Settings, read from the environment once."""
    return Settings()
