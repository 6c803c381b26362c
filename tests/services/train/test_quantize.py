"""services.train.quantize: the int8 and graph-optimised copies of a model folder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest

from services.train.__main__ import main
from services.train.export import export_model
from services.train.fit import fit
from services.train.quantize import answer_agreement, calibration_crops, optimize_model, quantize_model
from services.common.onnx_model import load_model_card
from tests.services.train.conftest import toy_settings
from tests.support import REPO

SAMPLE_LSP = REPO / "data" / "sample" / "lspet-sample"


@pytest.fixture(scope="module")
def hybrid_dir(toy_shards, tmp_path_factory) -> Path:
    """A compact hybrid with context and refine stages, trained briefly and exported with the test-time flip."""
    run = tmp_path_factory.mktemp("quantize-run")
    settings = toy_settings(toy_shards, run / "fit", head="hybrid", max_steps=8, context_blocks=1,
                            refine_blocks=1)
    result = fit(settings, command="pytest hybrid_dir")
    out = run / "model"
    export_model(result.checkpoint, out, model_id="toy-hybrid", flip=True)
    return out


@pytest.fixture(scope="module")
def crops() -> tuple[np.ndarray, np.ndarray]:
    """(calibration crops, other crops to compare on) of the committed LSPET sample photos, fixed by seeds."""
    calib = calibration_crops(SAMPLE_LSP, 24, seed=0)
    calib_bytes = {c.tobytes() for c in calib}
    other = [c for c in calibration_crops(SAMPLE_LSP, 48, seed=1) if c.tobytes() not in calib_bytes]
    return calib, np.stack(other[:16])


def test_calibration_crops_are_seeded_person_crops_of_the_chosen_photos():
    crops = calibration_crops(SAMPLE_LSP, 5, seed=3)
    assert crops.shape == (5, 3, 220, 220) and crops.dtype == np.float32
    assert 0.0 <= crops.min() and crops.max() <= 255.0 and crops.std() > 10.0  # photos, not padding
    np.testing.assert_array_equal(calibration_crops(SAMPLE_LSP, 5, seed=3), crops)
    only = calibration_crops(SAMPLE_LSP, 5, seed=3, include_ids={"lspet-sample/im00001"})
    assert len(only) == 1  # at most the photos asked for


def test_the_int8_graph_answers_close_to_the_float_graph(hybrid_dir, crops, tmp_path):
    calib, other = crops
    card = quantize_model(hybrid_dir, tmp_path / "int8", calib)
    source = load_model_card(hybrid_dir)
    assert card["derived"]["from_version"] == source["version"] and card["version"] != source["version"]
    assert card["derived"]["settings"]["calibration_crops"] == len(calib)
    assert card["test_time_flip"] and card["top_k"] == source["top_k"]
    graph = onnx.load(str(tmp_path / "int8" / "model.onnx"))
    int8_weights = [t for t in graph.graph.initializer if t.data_type == onnx.TensorProto.INT8]
    assert len(int8_weights) >= 5  # the backbone's convolutions hold int8 weights
    agreement = answer_agreement(hybrid_dir, tmp_path / "int8", other)
    assert agreement["crops"] == 16
    # A joint whose scores have two near-equal peaks may move further; most move by a fraction of a px.
    assert agreement["pose_2d_px"]["mean"] < 1.0 and agreement["pose_2d_px"]["p90"] < 2.0
    assert agreement["top1_score_max_difference"] < 0.05
    assert agreement["top1_class_same"] >= 0.75


def test_a_graph_compared_with_itself_agrees_exactly(hybrid_dir, crops):
    agreement = answer_agreement(hybrid_dir, hybrid_dir, crops[1][:4])
    assert agreement["pose_2d_px"]["max"] == 0.0 and agreement["pose_3d_mm"]["max"] == 0.0
    assert agreement["top1_class_same"] == 1.0 and agreement["top1_score_max_difference"] == 0.0


def test_the_optimised_graph_answers_as_its_source(hybrid_dir, crops, tmp_path):
    card = optimize_model(hybrid_dir, tmp_path / "opt")
    assert card["derived"]["step"] == "optimize"
    agreement = answer_agreement(hybrid_dir, tmp_path / "opt", crops[1][:8])
    assert agreement["pose_2d_px"]["max"] < 1e-2 and agreement["top1_score_max_difference"] < 1e-5


def test_the_quantize_command_writes_a_valid_model_folder(hybrid_dir, tmp_path, capsys):
    out = tmp_path / "int8"
    assert main(["quantize", "--model", str(hybrid_dir), "--out", str(out), "--lsp", str(SAMPLE_LSP),
                 "--count", "8", "--check", "8", "--method", "percentile"]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed["version"] == load_model_card(out)["version"]
    assert printed["derived"]["settings"]["calibration_method"] == "percentile"
    assert printed["agreement"]["crops"] == 8
