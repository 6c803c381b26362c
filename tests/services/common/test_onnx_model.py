"""The model-card contract, checked by opening tiny hand-built ONNX graphs (no torch needed)."""

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper

from services.common.onnx_model import load_model_card
from shared import modelcard
from shared.errors import ModelCardError
from shared.shards import sha256_file
from shared.skeleton import JOINTS


def _contract_onnx(path, t, batch="batch", names=tuple(modelcard.OUTPUT_NAMES)):
    """A graph with the contract's input and outputs: slices of the flattened image."""
    def const(name, values):
        return helper.make_tensor(name, TensorProto.INT64, [len(values)], values)

    nodes = [helper.make_node("Flatten", ["image"], ["flat"], axis=1)]
    inits = [const("zero", [0]), const("one", [1])]
    for out, (dims, n) in zip(names, (([t], t), ([t], t), ([t, 14, 3], t * 42), ([t, 14, 2], t * 28))):
        inits += [const(f"end_{out}", [n]), const(f"shape_{out}", [-1, *dims])]
        nodes.append(helper.make_node("Slice", ["flat", "zero", f"end_{out}", "one"], [f"s_{out}"]))
        raw = f"r_{out}" if out == names[1] else out
        nodes.append(helper.make_node("Reshape", [f"s_{out}", f"shape_{out}"], [raw]))
        if out == names[1]:
            nodes.append(helper.make_node("Cast", [raw], [out], to=TensorProto.INT64))
    outputs = [helper.make_tensor_value_info(names[0], TensorProto.FLOAT, [batch, t]),
               helper.make_tensor_value_info(names[1], TensorProto.INT64, [batch, t]),
               helper.make_tensor_value_info(names[2], TensorProto.FLOAT, [batch, t, 14, 3]),
               helper.make_tensor_value_info(names[3], TensorProto.FLOAT, [batch, t, 14, 2])]
    graph = helper.make_graph(nodes, "contract", [helper.make_tensor_value_info(
        "image", TensorProto.FLOAT, [batch, 3, 220, 220])], outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, path)


def _card(model_dir, head="classifier", k=80):
    t = modelcard.expected_top_k(head, k)
    return {"id": "toy", "version": "1", "created": "2026-01-01T00:00:00+00:00", "architecture": "compact",
            "head": head, "num_classes": k, "top_k": t,
            "input": {"name": "image", "shape": [None, 3, 220, 220], "color": "RGB", "range": [0, 255],
                      "mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0]},
            "joints": list(JOINTS), "outputs": list(modelcard.OUTPUT_NAMES), "units": dict(modelcard.UNITS),
            "training": {"manifests": [], "command": "", "steps": 0, "seed": 0}, "metrics": {},
            "onnx_sha256": sha256_file(model_dir / "model.onnx")}


def _write(model_dir, card):
    (model_dir / "model.json").write_text(json.dumps(card))


@pytest.mark.parametrize("head,k,t", [("classifier", 80, 50), ("classifier", 7, 7), ("regressor", 70, 1)])
def test_a_matching_card_loads(tmp_path, head, k, t):
    _contract_onnx(tmp_path / "model.onnx", t)
    _write(tmp_path, _card(tmp_path, head, k))
    card = load_model_card(tmp_path)
    assert card["top_k"] == t
    out = ort.InferenceSession(str(tmp_path / "model.onnx")).run(None, {"image": np.zeros((2, 3, 220, 220),
                                                                                          np.float32)})
    assert [o.shape for o in out] == [(2, t), (2, t), (2, t, 14, 3), (2, t, 14, 2)]


@pytest.mark.parametrize("change,field", [
    (lambda c: c.update(onnx_sha256="0" * 64), "onnx_sha256"),
    (lambda c: c.update(top_k=50, num_classes=7), "top_k"),
    (lambda c: c.update(joints=list(reversed(JOINTS))), "joints"),
    (lambda c: c.update(outputs=["scores", "ids", "poses_3d", "poses_2d"]), "outputs"),
    (lambda c: c["input"].update(color="BGR"), "input"),
    (lambda c: c.update(head="ranker"), "head"),
    (lambda c: c.pop("metrics"), "card"),
])
def test_a_card_that_does_not_match_is_refused(tmp_path, change, field):
    _contract_onnx(tmp_path / "model.onnx", 50)
    card = _card(tmp_path)
    change(card)
    _write(tmp_path, card)
    with pytest.raises(ModelCardError) as err:
        load_model_card(tmp_path)
    assert err.value.fields["field"] == field


@pytest.mark.parametrize("graph,field", [
    (dict(t=7), "outputs.scores"),                       # the graph's T is not the card's 50
    (dict(t=50, batch=1), "input.shape"),                # no dynamic batch axis
    (dict(t=50, names=("scores", "class_ids", "poses_2d", "poses_3d")), "outputs"),
])
def test_a_graph_that_breaks_the_contract_is_refused(tmp_path, graph, field):
    _contract_onnx(tmp_path / "model.onnx", **graph)
    _write(tmp_path, _card(tmp_path))
    with pytest.raises(ModelCardError) as err:
        load_model_card(tmp_path)
    assert err.value.fields["field"] == field


def test_missing_or_broken_files_are_clear_errors(tmp_path):
    with pytest.raises(ModelCardError, match="model.json not found"):
        load_model_card(tmp_path)
    (tmp_path / "model.json").write_text("{not json")
    with pytest.raises(ModelCardError, match="unreadable JSON"):
        load_model_card(tmp_path)
    (tmp_path / "model.onnx").write_bytes(b"not an onnx graph")
    _write(tmp_path, _card(tmp_path))
    with pytest.raises(ModelCardError, match="onnxruntime cannot load"):
        load_model_card(tmp_path)
