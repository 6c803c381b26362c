"""services.infer.config: INFER_* variables and defaults."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from pydantic import ValidationError

from services.infer.config import Settings
from tests.support import REPO


def test_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    for key in ("INFER_MODEL_DIR", "INFER_MAX_UPLOAD_BYTES", "INFER_MAX_PIXELS"):
        monkeypatch.delenv(key, raising=False)
    settings = Settings()
    assert settings.model_dir == REPO / "models" / "default"
    assert settings.max_upload_bytes == 10 * 1024 * 1024
    assert settings.min_side == 8


def test_reads_the_infer_prefix(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("INFER_MODEL_DIR", str(tmp_path))
    monkeypatch.setenv("INFER_MAX_PIXELS", "12345")
    monkeypatch.setenv("INFER_INTRA_OP_THREADS", "2")
    settings = Settings()
    assert (settings.model_dir, settings.max_pixels, settings.intra_op_threads) == (tmp_path, 12345, 2)


def test_refuses_nonsense(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("INFER_MAX_UPLOAD_BYTES", "-1")
    with pytest.raises(ValidationError, match="max_upload_bytes"):
        Settings()


def test_the_cores_are_shared_out_among_the_workers(monkeypatch: pytest.MonkeyPatch) -> None:
    from services.infer.config import cores_per_worker

    assert [cores_per_worker(w, cores=8) for w in (1, 2, 3, 8, 16)] == [8, 4, 2, 1, 1]
    for key in ("INFER_WORKERS", "INFER_INTRA_OP_THREADS", "INFER_MAX_CONCURRENT_INFERENCES"):
        monkeypatch.delenv(key, raising=False)
    cores = os.cpu_count() or 1
    settings = Settings()
    assert (settings.workers, settings.execution_mode, settings.allow_spinning) == (0, "sequential", False)
    assert settings.worker_count() == cores  # the entry point starts one worker per core...
    # ...and tells them (INFER_WORKERS); a process not told so counts as the only one.
    assert settings.threads_per_worker() == cores and settings.inferences_per_worker() == cores
    monkeypatch.setenv("INFER_WORKERS", str(cores))
    assert Settings().threads_per_worker() == 1 and Settings().inferences_per_worker() == 1
    monkeypatch.setenv("INFER_WORKERS", str(2 * cores))
    assert Settings().threads_per_worker() == 1 and Settings().inferences_per_worker() == 1
    monkeypatch.setenv("INFER_INTRA_OP_THREADS", "3")
    monkeypatch.setenv("INFER_MAX_CONCURRENT_INFERENCES", "5")
    assert (Settings().threads_per_worker(), Settings().inferences_per_worker()) == (3, 5)


def test_refuses_an_unknown_execution_mode_and_no_workers(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("INFER_EXECUTION_MODE", "fastest")
    with pytest.raises(ValidationError, match="execution_mode"):
        Settings()
    monkeypatch.delenv("INFER_EXECUTION_MODE")
    monkeypatch.setenv("INFER_WORKERS", "-1")
    with pytest.raises(ValidationError, match="workers"):
        Settings()
