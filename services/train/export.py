"""Export a checkpoint to the shipped artifact: ``model.onnx`` + ``model.json``
(and, on request, ``weights.pt``: the torch weights, for fine-tuning).

The graph is ``models.ExportGraph`` (network, softmax, top-k, gather of the
class-mean poses), traced by torch's TorchScript-based ONNX exporter
(``dynamo=False``: the torch.export-based one needs onnxscript, which the
project does not depend on) at opset 17 with a dynamic batch axis. After
writing, the export checks that onnxruntime and torch agree on a random batch
and that the card validates against the graph (``shared.modelcard``), so a
bad artifact never leaves this function.

The ONNX graph has the batch norms folded into the convolutions, so training
cannot continue from it; ``weights.pt`` (``checkpoint.weights_only``: float32
weights, classes and mean pose, no optimiser state) is the start for
``fit --init-from``.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import torch

from services.common.onnx_model import load_model_card
from services.train.card import build_card
from services.train.checkpoint import graph_from_checkpoint, load_checkpoint, save_atomic, weights_only
from shared.camera import CROP_SIZE
from shared.errors import ModelCardError
from shared.modelcard import CARD_NAME, INPUT_NAME, MAX_TOP_K, ONNX_NAME, OUTPUT_NAMES, WEIGHTS_NAME
from shared.shards import write_json_atomic

OPSET = 17
PARITY_ATOL = 1e-4
POSE_RTOL = 1e-4
#: (poses_3d mm, poses_2d px): a hybrid's 3D pose is its 2D pose at the class's scale, about 4 to 10 mm a px.
POSE_ATOL = (0.1, 1e-2)


def export_onnx(graph: torch.nn.Module, path: str | os.PathLike) -> None:
    """Write an ExportGraph to ``path`` as ONNX with input ``image`` and a dynamic batch axis."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    example = torch.zeros(2, 3, CROP_SIZE, CROP_SIZE)
    graph = graph.eval()
    with warnings.catch_warnings():
        # The legacy exporter announces its own deprecation; the choice is documented above.
        warnings.simplefilter("ignore")
        torch.onnx.export(graph, (example,), str(tmp), dynamo=False, opset_version=OPSET,
                          input_names=[INPUT_NAME], output_names=list(OUTPUT_NAMES),
                          dynamic_axes={name: {0: "batch"} for name in (INPUT_NAME, *OUTPUT_NAMES)})
    os.replace(tmp, path)


def same_ranking(got_ids: np.ndarray, want_ids: np.ndarray, want_scores: np.ndarray, atol: float
                 ) -> np.ndarray | None:
    """Whether two top-k rankings name the same classes, in the same order but among near-equal scores.

    got_ids, want_ids: (B, T) class ids, best first; want_scores: (B, T) the
    reference's scores. Two classes whose scores lie within ``atol`` may swap
    ranks (float rounding decides their order), and a class ranked by one side
    only may stand where the reference's score is within ``atol`` of its last.
    Returns (B, T) int: the reference's rank of each ``got`` class, -1 for one
    past its top-k; None when the rankings disagree beyond that.
    """
    ranks = np.full(got_ids.shape, -1)
    for b, t in np.ndindex(*got_ids.shape):
        where = np.flatnonzero(want_ids[b] == got_ids[b, t])
        ranks[b, t] = where[0] if len(where) else -1
        score = want_scores[b, ranks[b, t]]  # -1: the class scores at most the reference's last
        if abs(want_scores[b, t] - score) > atol:
            return None
    return ranks


def check_parity(graph: torch.nn.Module, onnx_path: str | os.PathLike, batch: int = 2, seed: int = 0,
                 atol: float = PARITY_ATOL) -> float:
    """Run torch and onnxruntime on one random batch; returns the largest score difference.

    Raises ModelCardError when the scores differ by more than ``atol``, the
    top-k class ids differ (but for the order of classes whose scores lie
    within ``atol``: ``same_ranking``), or the poses of a class differ by more
    than ``POSE_RTOL`` relative (plus ``POSE_ATOL``'s mm or px).
    """
    import onnxruntime as ort

    x = np.random.default_rng(seed).uniform(0, 255, (batch, 3, CROP_SIZE, CROP_SIZE)).astype(np.float32)
    with torch.no_grad():
        want = [t.numpy() for t in graph.eval()(torch.from_numpy(x))]
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = session.run(list(OUTPUT_NAMES), {INPUT_NAME: x})
    diff = float(np.abs(got[0] - want[0]).max())
    ranks = same_ranking(got[1], want[1], want[0], atol)
    poses_agree = ranks is not None and all(
        np.allclose(g[b, t], w[b, ranks[b, t]], rtol=POSE_RTOL, atol=atol)
        for g, w, atol in zip(got[2:], want[2:], POSE_ATOL) for b, t in np.argwhere(ranks >= 0))
    if diff > atol or not poses_agree:
        raise ModelCardError(f"{onnx_path}: onnxruntime and torch disagree (max score difference {diff:.2e})",
                             field="onnx")
    return diff


def export_model(checkpoint: str | os.PathLike, out_dir: str | os.PathLike, metrics: dict | None = None,
                 model_id: str | None = None, refine: bool = True, flip: bool = False,
                 weights: bool = False, zoom: float = 1.0) -> dict:
    """Export a checkpoint into ``out_dir`` (model.onnx, model.json); returns the validated card.

    ``refine=False`` serves a hybrid model's class means instead of its 2D branch (for comparison);
    ``flip=True`` adds the test-time flip and ``zoom`` > 1 the network's view of the crop's centre enlarged
    (both ``models.ExportGraph``); ``weights=True`` also writes
    ``weights.pt`` (module docstring), and without it a stale one is removed.
    """
    ckpt = load_checkpoint(checkpoint)
    graph, _ = graph_from_checkpoint(ckpt, MAX_TOP_K, refine, flip, zoom)
    out_dir = Path(out_dir)
    onnx_path = out_dir / ONNX_NAME
    export_onnx(graph, onnx_path)
    check_parity(graph, onnx_path)
    write_json_atomic(out_dir / CARD_NAME, build_card(ckpt, onnx_path, metrics, model_id, refine=refine,
                                                          flip=flip, zoom=graph.zoom))
    if weights:
        save_atomic(weights_only(ckpt), out_dir / WEIGHTS_NAME)
    else:  # the weights of an earlier export would not be this model's
        (out_dir / WEIGHTS_NAME).unlink(missing_ok=True)
    return load_model_card(out_dir)
