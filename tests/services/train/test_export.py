import json

import numpy as np
import onnxruntime as ort
import pytest
import torch

from services.common.onnx_model import load_model_card
from services.train.export import export_model, export_onnx
from services.train.graph import ExportGraph
from services.train.models import build_model
from shared.errors import ModelCardError
from shared.modelcard import OUTPUT_NAMES, WEIGHTS_NAME
from shared.skeleton import JOINTS


def _graph(arch, head, k=7, seed=0, flip=False, context_blocks=0, backbone_blocks=0, global_context=0,
           refine_blocks=0):
    torch.manual_seed(seed)
    net = build_model(arch, head, k, context_blocks, backbone_blocks, global_context, refine_blocks).eval()
    if context_blocks:  # a trained path, not its zero start
        torch.nn.init.normal_(net.joints.context[-1].weight, std=0.1)
    if global_context:
        torch.nn.init.normal_(net.joints.embedding.weight, std=0.1)
    if refine_blocks:
        torch.nn.init.normal_(net.joints.refine[-1].weight, std=0.1)
    for block in net.blocks.values():  # trained blocks, not the identity
        for residual in block:
            torch.nn.init.normal_(residual.body[-1].weight, std=0.1)
    if head == "regressor":
        return ExportGraph(net)
    return ExportGraph(net, torch.randn(k, 14, 3) * 300, torch.rand(k, 14, 2) * 220, top_k=50, flip=flip)


@pytest.mark.parametrize("arch,head,flip,context_blocks,backbone_blocks,global_context,refine_blocks", [
    ("compact", "classifier", False, 0, 0, 0, 0), ("compact", "regressor", False, 0, 0, 0, 0),
    ("compact", "hybrid", False, 0, 0, 0, 0), ("alexnet", "classifier", False, 0, 0, 0, 0),
    ("alexnet", "regressor", False, 0, 0, 0, 0), ("alexnet", "hybrid", False, 0, 0, 0, 0),
    ("compact", "classifier", True, 0, 0, 0, 0), ("compact", "hybrid", True, 0, 0, 0, 0),
    ("compact", "hybrid", True, 3, 0, 0, 0), ("alexnet", "hybrid", False, 3, 0, 0, 0),
    ("compact", "hybrid", True, 3, 1, 0, 0), ("compact", "regressor", False, 0, 2, 0, 0),
    ("compact", "hybrid", True, 3, 2, 1, 0), ("compact", "hybrid", False, 0, 0, 0, 3),
    ("compact", "hybrid", True, 3, 2, 1, 3)])
def test_onnx_and_torch_agree(tmp_path, arch, head, flip, context_blocks, backbone_blocks, global_context,
                              refine_blocks):
    graph = _graph(arch, head, flip=flip, context_blocks=context_blocks, backbone_blocks=backbone_blocks,
                   global_context=global_context, refine_blocks=refine_blocks).eval()
    export_onnx(graph, tmp_path / "model.onnx")
    session = ort.InferenceSession(str(tmp_path / "model.onnx"), providers=["CPUExecutionProvider"])
    assert [o.name for o in session.get_outputs()] == list(OUTPUT_NAMES)
    x = np.random.default_rng(1).uniform(0, 255, (3, 3, 220, 220)).astype(np.float32)  # batch 3 != traced 2
    got = session.run(None, {"image": x})
    with torch.no_grad():
        want = [t.numpy() for t in graph(torch.from_numpy(x))]
    t = 1 if head == "regressor" else 7
    assert [g.shape for g in got] == [(3, t), (3, t), (3, t, 14, 3), (3, t, 14, 2)]
    np.testing.assert_allclose(got[0], want[0], atol=1e-4)
    np.testing.assert_array_equal(got[1], want[1])
    np.testing.assert_allclose(got[2], want[2], rtol=1e-4, atol=1e-2)
    np.testing.assert_allclose(got[3], want[3], rtol=1e-4, atol=1e-3)
    if head == "regressor":
        assert (got[0] == 1.0).all() and (got[1] == -1).all()


def test_export_of_a_trained_run_writes_a_valid_card(trained_run, tmp_path):
    result, settings = trained_run
    card = export_model(result.checkpoint, tmp_path / "model", model_id="toy-pose")
    assert card == load_model_card(tmp_path / "model")
    assert card["id"] == "toy-pose" and card["architecture"] == "compact" and card["head"] == "classifier"
    assert card["num_classes"] == 4 and card["top_k"] == 4 and card["joints"] == list(JOINTS)
    assert card["input"]["shape"] == [None, 3, 220, 220] and len(card["input"]["mean"]) == 3
    assert card["training"]["steps"] == 16 and card["training"]["seed"] == 0
    assert card["training"]["command"] == "pytest trained_run"
    assert card["training"]["manifests"] == [{"path": str(settings.shards[0] / "manifest.json"), "sha256": None}]
    assert card["metrics"]["validation"]["class_accuracy"]["top1"] == result.val["class_accuracy"]["top1"]
    assert card["version"] == card["onnx_sha256"][:12]


def test_a_card_edited_after_export_is_refused(trained_run, tmp_path):
    result, _ = trained_run
    export_model(result.checkpoint, tmp_path / "model")
    card = json.loads((tmp_path / "model" / "model.json").read_text())
    card["num_classes"] = 5000  # T would have to be 50
    (tmp_path / "model" / "model.json").write_text(json.dumps(card))
    with pytest.raises(ModelCardError, match="top_k"):
        load_model_card(tmp_path / "model")


def test_exported_weights_start_a_fine_tuning_run_and_give_the_same_graph(trained_run, toy_shards, tmp_path):
    from services.train.export import check_parity
    from services.train.checkpoint import RESUME_STATE, graph_from_checkpoint, load_checkpoint
    from services.train.fit import fit
    from tests.services.train.conftest import toy_settings

    result, _ = trained_run
    export_model(result.checkpoint, tmp_path / "model", weights=True)
    weights_path = tmp_path / "model" / WEIGHTS_NAME
    full, weights = load_checkpoint(result.checkpoint), load_checkpoint(weights_path)
    assert set(full) - set(weights) == set(RESUME_STATE)
    assert weights_path.stat().st_size < 0.6 * result.checkpoint.stat().st_size  # AdamW keeps 2 moments per weight
    # The weights rebuild the graph that was exported: onnxruntime on the ONNX file agrees with it.
    graph, _ = graph_from_checkpoint(weights)
    check_parity(graph, tmp_path / "model" / "model.onnx")
    # A fine-tuning run starts from them (lr ~ 0: the weights stay).
    tuned = fit(toy_settings(toy_shards, tmp_path / "tuned", init_from=weights_path, lr=1e-12, max_steps=1,
                             weight_decay=0.0))
    name = next(n for n in full["model"] if n.endswith("weight"))
    torch.testing.assert_close(load_checkpoint(tuned.checkpoint)["model"][name], full["model"][name])
    # An export without weights removes the stale file.
    export_model(result.checkpoint, tmp_path / "model")
    assert not weights_path.exists()


def test_same_ranking_allows_only_near_ties_to_swap():
    from services.train.export import same_ranking

    want_ids = np.array([[7, 3, 5, 1]])
    scores = np.array([[0.5, 0.2, 0.19999, 0.1]])
    np.testing.assert_array_equal(same_ranking(want_ids, want_ids, scores, 1e-4), [[0, 1, 2, 3]])
    # Classes 3 and 5 score within 1e-4 of each other: their order is rounding's.
    np.testing.assert_array_equal(same_ranking(np.array([[7, 5, 3, 1]]), want_ids, scores, 1e-4), [[0, 2, 1, 3]])
    assert same_ranking(np.array([[7, 5, 3, 1]]), want_ids, scores, 1e-6) is None  # not within 1e-6
    assert same_ranking(np.array([[3, 7, 5, 1]]), want_ids, scores, 1e-4) is None  # 0.5 against 0.2
    # A class outside the reference's top-k may stand only where its scores reach down to the last.
    np.testing.assert_array_equal(same_ranking(np.array([[7, 3, 5, 9]]), want_ids, scores, 1e-4), [[0, 1, 2, -1]])
    assert same_ranking(np.array([[7, 9, 5, 1]]), want_ids, scores, 1e-4) is None


def test_check_parity_refuses_a_graph_that_is_not_the_exported_one(trained_run, tmp_path):
    from services.train.export import check_parity
    from services.train.checkpoint import graph_from_checkpoint, load_checkpoint

    result, _ = trained_run
    export_model(result.checkpoint, tmp_path / "model")
    graph, _ = graph_from_checkpoint(load_checkpoint(result.checkpoint))
    assert check_parity(graph, tmp_path / "model" / "model.onnx") < 1e-4
    with torch.no_grad():
        next(p for p in graph.parameters() if p.ndim == 4).mul_(3.0)  # another network
    with pytest.raises(ModelCardError, match="disagree"):
        check_parity(graph, tmp_path / "model" / "model.onnx")
