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


def session_options(intra_op_threads: int = 0, inter_op_threads: int = 1, execution_mode: str = "sequential",
                    allow_spinning: bool = False) -> ort.SessionOptions:
    """onnxruntime options of a CPU session, all graph optimisations on (infer's Settings of the same names).

    ``intra_op_threads`` 0 lets onnxruntime choose; ``execution_mode`` is
    "sequential" or "parallel" (independent branches at once, on
    ``inter_op_threads``); without ``allow_spinning`` idle pool threads sleep
    at once instead of spinning, which leaves the cores to the HTTP work.
    """
    modes = {"sequential": ort.ExecutionMode.ORT_SEQUENTIAL, "parallel": ort.ExecutionMode.ORT_PARALLEL}
    if execution_mode not in modes:
        raise ValueError(f"execution_mode {execution_mode!r} is not one of {sorted(modes)}")
    options = ort.SessionOptions()
    options.intra_op_num_threads = intra_op_threads
    options.inter_op_num_threads = inter_op_threads
    options.execution_mode = modes[execution_mode]
    spin = "1" if allow_spinning else "0"
    options.add_session_config_entry("session.intra_op.allow_spinning", spin)
    options.add_session_config_entry("session.inter_op.allow_spinning", spin)
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return options


def open_session(model_dir: str | os.PathLike, options: ort.SessionOptions | None = None
                 ) -> tuple[dict, ort.InferenceSession]:
    """The card and a CPU onnxruntime session of ``model_dir`` (``options``: default ``session_options()``).

    Raises shared.errors.ModelCardError when the artifact is missing, does
    not load, or does not match its card.
    """
    card = read_model_card(model_dir)
    options = options or session_options()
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
