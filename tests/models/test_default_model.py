"""The shipped default model: what the recipe says it ships, valid, small, and measured on real photos."""

import json

from services.common.onnx_model import load_model_card
from services.train.checkpoint import RESUME_STATE, graph_from_checkpoint, load_checkpoint
from services.train.export import check_parity
from services.train.graph import zoomed_size
from services.train.lifted_graph import LIFTER_NAME, LiftedGraph
from services.train.lifting_train import load_lifter
from shared.camera import CROP_SIZE
from shared.modelcard import ONNX_NAME, WEIGHTS_NAME
from shared.shards import sha256_file
from shared.sources import read_id_list
from tests.support import REPO

MODEL = REPO / "models" / "default"
CONFIG = json.loads((REPO / "recipes" / "default" / "config.json").read_text())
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


def test_its_torch_weights_rebuild_the_shipped_graph():
    card = load_model_card(MODEL)
    weights = load_checkpoint(MODEL / WEIGHTS_NAME)
    assert not set(RESUME_STATE) & set(weights)  # a start for fine-tuning, not a run to resume
    assert (weights["arch"], weights["head"], weights["num_classes"]) == (card["architecture"], card["head"],
                                                                          card["num_classes"])
    graph, _ = graph_from_checkpoint(weights, card["top_k"], refine="branch" in card["answer"]["pose_2d"],
                                     flip=card["test_time_flip"], zoom=card["test_time_zoom"])
    if "lifting" in card:  # lifted hypotheses: the image network's graph, then the shipped lifting network
        assert sha256_file(MODEL / LIFTER_NAME) == card["lifting"]["weights_sha256"]
        graph = LiftedGraph(graph, load_lifter(MODEL / LIFTER_NAME)[0], card["lifting"]["alpha"],
                            card["lifting"]["keep_top1_2d"]).eval()
    check_parity(graph, MODEL / ONNX_NAME)  # raises when onnxruntime on the shipped file disagrees
    # Served as the recipe's config says (``reexport`` ships it so when the config changes).
    assert card["test_time_flip"] == CONFIG["flip_test"]
    assert card["test_time_zoom"] == zoomed_size(CONFIG.get("test_zoom", 1.0)) / CROP_SIZE
