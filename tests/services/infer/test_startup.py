"""Start-up: a model whose card does not match its graph stops the process with a clear message;
importing the app loads no model."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support import REPO, free_port


def start(model_dir: Path) -> subprocess.CompletedProcess:
    """Run the server over model_dir until it exits (it must, by refusing to start)."""
    return subprocess.run(
        [sys.executable, "-m", "uvicorn", "services.infer.app:app", "--host", "127.0.0.1",
         "--port", str(free_port())],
        cwd=REPO, env={**os.environ, "INFER_MODEL_DIR": str(model_dir)},
        capture_output=True, text=True, timeout=60,
    )


def edit_card(model_dir: Path, target: Path, **changes: object) -> Path:
    shutil.copytree(model_dir, target)
    card = json.loads((target / "model.json").read_text())
    (target / "model.json").write_text(json.dumps({**card, **changes}))
    return target


@pytest.mark.parametrize(("changes", "field"), [
    ({"top_k": 7}, "top_k"),
    ({"onnx_sha256": "0" * 64}, "onnx_sha256"),
    ({"joints": ["a"] * 14}, "joints"),
])
def test_card_mismatch_refuses_to_start(model_dir: Path, tmp_path: Path, changes: dict, field: str) -> None:
    result = start(edit_card(model_dir, tmp_path / "model", **changes))
    assert result.returncode != 0
    lines = [line for line in result.stderr.splitlines() if line.startswith("refusing to start:")]
    assert len(lines) == 1, result.stderr
    assert f"model.json: {field}:" in lines[0]


def test_missing_model_refuses_to_start(tmp_path: Path) -> None:
    result = start(tmp_path / "no-such-model")
    assert result.returncode != 0
    assert "refusing to start:" in result.stderr and "model.json not found" in result.stderr


def test_importing_the_app_loads_no_model(tmp_path: Path) -> None:
    code = "import services.infer.app as a; assert a.app.state.model is None; print(len(a.app.openapi()['paths']))"
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60,
                            env={**os.environ, "INFER_MODEL_DIR": str(tmp_path / "absent")})
    assert result.returncode == 0, result.stderr
    assert int(result.stdout) >= 6
