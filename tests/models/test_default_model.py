"""The shipped default model: what the recipe says it ships, valid, small, and measured on real photos."""

import json

import numpy as np
import onnxruntime as ort

from services.common.onnx_model import load_model_card
from services.train.checkpoint import RESUME_STATE, graph_from_checkpoint, load_checkpoint
from services.train.export import check_parity, export_onnx
from services.train.graph import zoomed_size
from services.train.lifted_graph import LIFTER_NAME, LiftedGraph
from services.train.lifting import RETARGET_SEGMENTS
from services.train.lifting_train import load_lifter
from services.train.quantize import calibration_crops
from shared.camera import CROP_SIZE
from shared.modelcard import INPUT_NAME, ONNX_NAME, OUTPUT_NAMES, WEIGHTS_NAME
from shared.shards import sha256_file
from shared.sources import read_id_list
from tests.support import REPO

MODEL = REPO / "models" / "default"
CONFIG = json.loads((REPO / "recipes" / "default" / "config.json").read_text())
SAMPLE_LSP = REPO / "data" / "sample" / "lspet-sample"
HELD_OUT = len(read_id_list(REPO / "recipes" / "default" / "val_ids.json"))


def test_the_default_model_is_the_recipes_shipped_run_and_under_40_mb():
    card = load_model_card(MODEL)  # checks the card against the ONNX graph
    assert card["id"] == CONFIG["model_ids"][CONFIG["ship"]]
    assert sum(p.stat().st_size for p in MODEL.iterdir()) < 40 * 2 ** 20  # graph, card and torch weights
    assert card["training"]["reproduce"] and card["training"]["steps"] > 0


def test_its_card_carries_the_held_out_real_photo_metrics():
    card = load_model_card(MODEL)
    real = card["metrics"][f"lsp:lspet/onnx:{card['id']}"]
    # The held-out photos that pass the annotation checks (a few do not).
    assert 0.95 * HELD_OUT <= real["samples"] <= HELD_OUT
    top1, oracle = real["pose_2d_px"]["top1"]["all"], real["pose_2d_px"]["oracle"]["all"]
    assert 0 < oracle <= top1
    assert card["metrics"]["lsp:lspet/mean-pose"]["samples"] == real["samples"]


def rebuilt_graph(card: dict):
    """The graph that the shipped torch weights (and lifting network) make under the card's settings."""
    weights = load_checkpoint(MODEL / WEIGHTS_NAME)
    assert not set(RESUME_STATE) & set(weights)  # a start for fine-tuning, not a run to resume
    assert (weights["arch"], weights["head"], weights["num_classes"]) == (card["architecture"], card["head"],
                                                                          card["num_classes"])
    graph, _ = graph_from_checkpoint(weights, card["top_k"], refine="branch" in card["answer"]["pose_2d"],
                                     flip=card["test_time_flip"], zoom=card["test_time_zoom"])
    if "lifting" in card:  # lifted hypotheses: the image network's graph, then the shipped lifting network
        lifting = card["lifting"]
        assert sha256_file(MODEL / LIFTER_NAME) == lifting["weights_sha256"]
        lengths = lifting.get("segment_lengths_mm")
        graph = LiftedGraph(graph, load_lifter(MODEL / LIFTER_NAME)[0], lifting["alpha"], lifting["keep_top1_2d"],
                            None if lengths is None else [lengths[name] for name in RETARGET_SEGMENTS],
                            lifting.get("mean_top1", False)).eval()
    return graph


def test_its_torch_weights_rebuild_the_shipped_graph(tmp_path):
    card = load_model_card(MODEL)
    graph = rebuilt_graph(card)
    if card.get("derived", {}).get("step") == "quantize":
        # An int8 copy: the rebuilt float graph and the shipped one answer alike on real crops.
        export_onnx(graph, tmp_path / ONNX_NAME)
        crops = calibration_crops(SAMPLE_LSP, 16, seed=1)
        ref, got = (ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(
            list(OUTPUT_NAMES), {INPUT_NAME: crops}) for path in (tmp_path / ONNX_NAME, MODEL / ONNX_NAME))
        assert np.linalg.norm(ref[3][:, 0] - got[3][:, 0], axis=-1).mean() < 1.5  # top-1 2D, px
        assert np.linalg.norm(ref[2][:, 0] - got[2][:, 0], axis=-1).mean() < 15.0  # top-1 3D, mm
        assert np.mean(ref[1][:, 0] == got[1][:, 0]) >= 0.75
    else:
        check_parity(graph, MODEL / ONNX_NAME)  # raises when onnxruntime on the shipped file disagrees
    # Served as the recipe's config says (``reexport`` ships it so when the config changes).
    assert card["test_time_flip"] == CONFIG["flip_test"]
    assert card["test_time_zoom"] == zoomed_size(CONFIG.get("test_zoom", 1.0)) / CROP_SIZE
