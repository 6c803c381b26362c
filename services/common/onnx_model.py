"""Opening a model artifact under onnxruntime, checked against its card (train and infer share it).

The contract and its pure checks are ``shared.modelcard``; this module adds
the runtime: it opens the graph once, checks the card against the files and
the graph's signature against the card, and hands back both.
"""

from __future__ import annotations

import os
from pathlib import Path

import onnxruntime as ort

from shared.modelcard import (ONNX_NAME, GraphPort, check_graph_signature, graph_load_error,
                              read_model_card)


def ports(args) -> list[GraphPort]:
    """onnxruntime's NodeArgs as GraphPorts."""
    return [GraphPort(a.name, a.type, a.shape) for a in args]


def open_session(model_dir: str | os.PathLike, intra_op_threads: int = 0, inter_op_threads: int = 1
                 ) -> tuple[dict, ort.InferenceSession]:
    """The card and a CPU onnxruntime session of ``model_dir`` (all graph optimisations on).

    Raises shared.errors.ModelCardError when the artifact is missing, does
    not load, or does not match its card.
    """
    card = read_model_card(model_dir)
    options = ort.SessionOptions()
    options.intra_op_num_threads = intra_op_threads
    options.inter_op_num_threads = inter_op_threads
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        session = ort.InferenceSession(str(Path(model_dir) / ONNX_NAME), options,
                                       providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own untyped errors for a bad graph
        raise graph_load_error(model_dir, e) from e
    check_graph_signature(card, ports(session.get_inputs()), ports(session.get_outputs()), model_dir)
    return card, session


def load_model_card(model_dir: str | os.PathLike) -> dict:
    """The card of ``model_dir``, checked against its files and its graph (``open_session``)."""
    return open_session(model_dir)[0]
