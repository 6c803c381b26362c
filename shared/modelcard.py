"""The model artifact contract: ``model.onnx`` + ``model.json`` (the model card).

Written by ``services/train`` (export), read by ``services/infer``. The graph:

- input ``image``: float32 (B, 3, 220, 220), RGB, values 0..255; the graph
  normalises with the card's ``input.mean``/``input.std`` itself.
- outputs, in this order: ``scores`` (B, T) float32 softmax probabilities
  sorted descending, ``class_ids`` (B, T) int64, ``poses_3d`` (B, T, 14, 3)
  float32 mm (camera frame, torso-centred), ``poses_2d`` (B, T, 14, 2)
  float32 px in the 220x220 normalisation box.
- T is the card's ``top_k``: min(50, K) for a classifier, 1 for the
  regressor (whose scores are 1.0 and class ids -1).

``read_model_card`` reads the card and checks it against the files (its
fields, the graph's sha256); ``check_graph_signature`` checks the graph's
inputs and outputs, as an ONNX runtime reports them, against the card. Any
mismatch raises ``ModelCardError`` naming the field. Both are pure: the
services open the graph (``services.common.onnx_model``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

from shared.camera import CROP_SIZE
from shared.errors import ModelCardError
from shared.shards import sha256_file
from shared.skeleton import JOINTS, NUM_JOINTS

CARD_NAME = "model.json"
ONNX_NAME = "model.onnx"
#: Optional beside them: the torch weights (services.train.export), a start for fine-tuning.
WEIGHTS_NAME = "weights.pt"
INPUT_NAME = "image"
INPUT_SHAPE = [None, 3, CROP_SIZE, CROP_SIZE]
OUTPUT_NAMES = ["scores", "class_ids", "poses_3d", "poses_2d"]
MAX_TOP_K = 50
HEADS = ("classifier", "regressor", "hybrid")
UNITS = {"pose_3d": "mm, camera frame, torso-centred", "pose_2d": "px, 220x220 normalisation box"}
REQUIRED = ("id", "version", "created", "architecture", "head", "num_classes", "top_k", "input", "joints",
            "outputs", "units", "training", "metrics", "onnx_sha256")
_ORT_TYPES = {"scores": "tensor(float)", "class_ids": "tensor(int64)", "poses_3d": "tensor(float)",
              "poses_2d": "tensor(float)"}


def expected_top_k(head: str, num_classes: int) -> int:
    """T of the contract: min(50, K) for a classifier or hybrid, 1 for the regressor."""
    return 1 if head == "regressor" else min(MAX_TOP_K, num_classes)


def _fail(model_dir: Path, field: str, problem: str) -> ModelCardError:
    return ModelCardError(f"{model_dir / CARD_NAME}: {field}: {problem}", field=field)


def _static(dim: object) -> int | None:
    """A fixed ONNX dimension as int; None for a symbolic (dynamic) one."""
    return dim if isinstance(dim, int) else None


def validate_card(card: dict, onnx_path: str | os.PathLike) -> None:
    """Check a card's fields and the sha256 of its ONNX file; raises ModelCardError on the first mismatch."""
    onnx_path = Path(onnx_path)
    where = onnx_path.parent
    if not isinstance(card, dict):
        raise _fail(where, "card", "is not a JSON object")
    missing = [k for k in REQUIRED if k not in card]
    if missing:
        raise _fail(where, "card", f"missing fields {missing}")
    head, k, top_k = card["head"], card["num_classes"], card["top_k"]
    if head not in HEADS:
        raise _fail(where, "head", f"{head!r} is not one of {HEADS}")
    if not isinstance(k, int) or k < 1:
        raise _fail(where, "num_classes", f"{k!r} is not a positive integer")
    if top_k != expected_top_k(head, k):
        raise _fail(where, "top_k", f"{top_k!r} but a {head} with K = {k} has T = {expected_top_k(head, k)}")
    if list(card["joints"]) != list(JOINTS):
        raise _fail(where, "joints", "not the LSP-14 joints in LSP order")
    if list(card["outputs"]) != OUTPUT_NAMES:
        raise _fail(where, "outputs", f"{card['outputs']!r}, expected {OUTPUT_NAMES}")
    spec = card["input"]
    if not isinstance(spec, dict) or spec.get("name") != INPUT_NAME or list(spec.get("shape", [])) != INPUT_SHAPE:
        raise _fail(where, "input", f"expected name {INPUT_NAME!r} and shape {INPUT_SHAPE}")
    if spec.get("color") != "RGB" or list(spec.get("range", [])) != [0, 255]:
        raise _fail(where, "input", "expected color 'RGB' and range [0, 255]")
    for key in ("mean", "std"):
        if not (isinstance(spec.get(key), list) and len(spec[key]) == 3):
            raise _fail(where, f"input.{key}", "expected 3 numbers")
    if not onnx_path.is_file():
        raise _fail(where, "onnx", f"{onnx_path} does not exist")
    if sha256_file(onnx_path) != card["onnx_sha256"]:
        raise _fail(where, "onnx_sha256", f"does not match {onnx_path.name}")


class GraphPort(NamedTuple):
    """One input or output of a graph, as an ONNX runtime reports it: its name, its type
    (``tensor(float)``) and its shape (an int per fixed dimension, anything else for a symbolic one)."""

    name: str
    type: str
    shape: Sequence[object]


def check_graph_signature(card: dict, inputs: Sequence[GraphPort], outputs: Sequence[GraphPort],
                          model_dir: str | os.PathLike) -> None:
    """Check a graph's inputs and outputs against the contract and the card's T (``top_k``).

    Raises ModelCardError naming the first field that does not match.
    """
    where, top_k = Path(model_dir), card["top_k"]
    if len(inputs) != 1 or inputs[0].name != INPUT_NAME or inputs[0].type != "tensor(float)":
        raise _fail(where, "input", f"graph inputs {[(i.name, i.type) for i in inputs]}, "
                                    f"expected one float input {INPUT_NAME!r}")
    shape = [_static(d) for d in inputs[0].shape]
    if shape != INPUT_SHAPE:
        raise _fail(where, "input.shape", f"graph has {list(inputs[0].shape)}, expected {INPUT_SHAPE} (dynamic batch)")
    if [o.name for o in outputs] != OUTPUT_NAMES:
        raise _fail(where, "outputs", f"graph outputs {[o.name for o in outputs]}, expected {OUTPUT_NAMES}")
    want = {"scores": [None, top_k], "class_ids": [None, top_k],
            "poses_3d": [None, top_k, NUM_JOINTS, 3], "poses_2d": [None, top_k, NUM_JOINTS, 2]}
    for out in outputs:
        got = [_static(d) for d in out.shape]
        if out.type != _ORT_TYPES[out.name]:
            raise _fail(where, f"outputs.{out.name}", f"type {out.type}, expected {_ORT_TYPES[out.name]}")
        # A symbolic dimension (None) is accepted where the contract fixes one: the
        # legacy exporter sometimes leaves a fixed T symbolic.
        if len(got) != len(want[out.name]) or any(g is not None and g != w for g, w in zip(got, want[out.name])):
            raise _fail(where, f"outputs.{out.name}", f"graph shape {list(out.shape)}, expected {want[out.name]}")


def graph_load_error(model_dir: str | os.PathLike, err: Exception) -> ModelCardError:
    """The error of a graph that an ONNX runtime cannot load."""
    return _fail(Path(model_dir), "onnx", f"onnxruntime cannot load the graph: {err}")


def read_model_card(model_dir: str | os.PathLike) -> dict:
    """Read ``model_dir/model.json`` and check it against ``model_dir/model.onnx``'s file.

    Returns the card. Raises ModelCardError when either file is missing or
    unreadable, or when the card does not hold together (fields, T versus K,
    joints, sha256); the graph's signature is ``check_graph_signature``'s.
    """
    model_dir = Path(model_dir)
    path = model_dir / CARD_NAME
    try:
        card = json.loads(path.read_text())
    except FileNotFoundError as e:
        raise _fail(model_dir, "card", "model.json not found") from e
    except (OSError, ValueError) as e:
        raise _fail(model_dir, "card", f"unreadable JSON: {e}") from e
    validate_card(card, model_dir / ONNX_NAME)
    return card
