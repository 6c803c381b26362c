"""services.infer.config: INFER_* variables and defaults."""

from __future__ import annotations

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
