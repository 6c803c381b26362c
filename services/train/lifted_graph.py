"""The served graph with lifted hypotheses: a hybrid ``ExportGraph`` followed by the lifting network.

    python -m services.train.lifted_graph --checkpoint WEIGHTS.pt --lifter LIFTER.pt --out DIR
        [--alpha A] [--flip-test] [--zoom Z] [--model-id ID] [--weights] [--project-top1]
        [--mean-top1] [--retarget-mocap SOURCE ...] [--metrics-from MODEL_DIR] [--metrics-3d FIGURES.json]

``LiftedGraph`` keeps the four outputs of the contract (``shared.modelcard``),
so infer needs no change:

- the image network answers its 2D pose (the 2D branch) and its top-T classes
  with their probabilities p, as the hybrid graph does;
- each class's camera-oriented mean 3D pose is an anchor, and the lifting
  network (``services.train.lifting``) lifts the 2D pose under each anchor: T
  3D poses (mm, camera frame, torso-centred) and their expected errors e;
  with ``--mean-top1``, the top-1 is then the mean of all T under the scores
  (``lifting.posterior_mean_top1``), and with ``--retarget-mocap``, each
  pose's segment lengths are set to the medians of that MoCap library
  (``lifting.retarget_bones``);
- the hypotheses are ranked by ``log p - alpha * log e``; ``scores`` are the
  softmax of that over the T, sorted descending, and ``class_ids`` follow;
- each hypothesis's ``poses_2d`` is its own weak-perspective projection
  (least-squares scale and offset, ``lifting.fit_projection``) fitted to the
  2D branch's pose, but for the top-1 with ``keep_top1_2d`` (the default), which
  answers the 2D branch itself: the projection of a 3D pose cannot follow every
  pixel of the 2D answer, and the 2D figures are the top-1's.

``export_lifted`` writes ``model.onnx`` and ``model.json`` (and, on request,
``weights.pt``, the image network's, and ``lifter.pt``), after the parity check
of ``export.check_parity``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn

from services.common.cli import source_arg
from services.common.onnx_model import load_model_card
from services.train.card import build_card
from services.train.checkpoint import graph_from_checkpoint, load_checkpoint, save_atomic, weights_only
from services.train.export import check_parity, export_onnx
from services.train.lifting import (RETARGET_SEGMENTS, LiftNet, fit_projection, lift, posterior_mean_top1,
                                    retarget_bones)
from services.train.lifting_eval import library_segment_lengths
from services.train.lifting_train import load_lifter
from shared.modelcard import CARD_NAME, MAX_TOP_K, ONNX_NAME, WEIGHTS_NAME
from shared.shards import sha256_file, write_json_atomic

LIFTER_NAME = "lifter.pt"
#: The card's metrics entry of the held-out-subject 3D figures (``--metrics-3d``).
HELDOUT_3D_KEY = "heldout_subject_3d"


class LiftedGraph(nn.Module):
    """image (B, 3, 220, 220) -> (scores (B, T), class_ids (B, T), poses_3d (B, T, 14, 3) mm,
    poses_2d (B, T, 14, 2) px): the module docstring's answer. ``base``: a hybrid ExportGraph that serves
    its 2D branch (``refine``)."""

    def __init__(self, base: nn.Module, lifter: LiftNet, alpha: float = 1.0, keep_top1_2d: bool = True,
                 segment_lengths: torch.Tensor | None = None, mean_top1: bool = False) -> None:
        super().__init__()
        if not getattr(base, "refine", False):
            raise ValueError("lifted hypotheses need a hybrid graph that serves its 2D branch")
        self.base, self.lifter = base, lifter.eval()
        self.alpha, self.keep_top1_2d, self.mean_top1 = float(alpha), bool(keep_top1_2d), bool(mean_top1)
        self.top_k = base.top_k
        self.zoom = base.zoom
        self.segment_lengths = (None if segment_lengths is None
                                else torch.as_tensor(segment_lengths, dtype=torch.float32))

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        scores, class_ids, _, poses_2d = self.base(image)
        pose_2d = poses_2d[:, 0]
        poses_3d, log_error = lift(self.lifter, pose_2d, self.base.means_3d[class_ids])
        logits = torch.log(scores.clamp_min(1e-12)) - self.alpha * log_error
        logits, order = torch.topk(logits, self.top_k, dim=1)
        class_ids = torch.gather(class_ids, 1, order)
        poses_3d = torch.gather(poses_3d, 1, order[..., None, None].expand_as(poses_3d))
        if self.mean_top1:
            poses_3d = posterior_mean_top1(poses_3d, logits)
        if self.segment_lengths is not None:
            poses_3d = retarget_bones(poses_3d, self.segment_lengths)
        projected = fit_projection(poses_3d, pose_2d.unsqueeze(1))
        if self.keep_top1_2d:
            projected = torch.cat([pose_2d.unsqueeze(1), projected[:, 1:]], dim=1)
        return torch.softmax(logits, dim=1), class_ids, poses_3d, projected


def lifted_card(card: dict, lifter_path: Path, alpha: float, keep_top1_2d: bool, metrics: dict | None,
                segment_lengths: list[float] | None = None, mean_top1: bool = False) -> dict:
    """The hybrid card of the same checkpoint, with the answer and the lifting network described."""
    card = dict(card)
    card["head"] = "hybrid"
    card["answer"] = {
        "pose_3d": ("the 2D branch's pose lifted to 3D by a network conditioned on each top-k class's "
                    "camera-oriented mean 3D pose (mm, camera frame, torso-centred)"
                    + ("; the top-1 is the mean of all the hypotheses weighted by their scores" if mean_top1 else "")
                    + ("; then every hypothesis's segment lengths set to the training MoCap's medians, each "
                       "segment along its lifted direction" if segment_lengths is not None else "")),
        "pose_2d": ("each hypothesis's weak-perspective projection of its pose_3d, scale and offset fitted "
                    "by least squares to the 2D branch's pose" + ("; the top-1 answers the 2D branch itself"
                                                                  if keep_top1_2d else "")),
        "scores": (f"softmax over the hypotheses of log p - {alpha:g} log e: p the classifier's probability "
                   "of the class, e the lifting network's expected PA-MPJPE of its pose"),
    }
    card["lifting"] = {"weights_sha256": sha256_file(lifter_path), "alpha": alpha, "keep_top1_2d": keep_top1_2d,
                       "mean_top1": mean_top1}
    if segment_lengths is not None:
        card["lifting"]["segment_lengths_mm"] = dict(zip(RETARGET_SEGMENTS, segment_lengths))
    if metrics is not None:
        card["metrics"] = metrics
    return card


def export_lifted(checkpoint: Path, lifter_path: Path, out_dir: Path, alpha: float, flip: bool, zoom: float,
                  model_id: str | None = None, weights: bool = False, keep_top1_2d: bool = True,
                  metrics: dict | None = None, segment_lengths: list[float] | None = None,
                  mean_top1: bool = False) -> dict:
    """Export the lifted graph of a hybrid checkpoint and a lifter into ``out_dir``; returns the card.
    ``segment_lengths``: (7,) mm of ``lifting.RETARGET_SEGMENTS`` to retarget the poses to; None: as lifted."""

    ckpt = load_checkpoint(checkpoint)
    base, _ = graph_from_checkpoint(ckpt, MAX_TOP_K, True, flip, zoom)
    graph = LiftedGraph(base, load_lifter(lifter_path)[0], alpha, keep_top1_2d, segment_lengths, mean_top1).eval()
    out_dir = Path(out_dir)
    onnx_path = out_dir / ONNX_NAME
    export_onnx(graph, onnx_path)
    check_parity(graph, onnx_path)
    card = build_card(ckpt, onnx_path, None, model_id, refine=True, flip=flip, zoom=graph.zoom)
    write_json_atomic(out_dir / CARD_NAME, lifted_card(card, lifter_path, alpha, keep_top1_2d, metrics,
                                                       segment_lengths, mean_top1))
    if weights:
        save_atomic(weights_only(ckpt), out_dir / WEIGHTS_NAME)
        if Path(lifter_path).resolve() != (out_dir / LIFTER_NAME).resolve():
            shutil.copyfile(lifter_path, out_dir / LIFTER_NAME)
    return load_model_card(out_dir)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.train.lifted_graph", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--lifter", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--alpha", type=float, default=1.0)
    p.add_argument("--flip-test", action="store_true")
    p.add_argument("--zoom", type=float, default=1.0)
    p.add_argument("--model-id")
    p.add_argument("--weights", action="store_true", help="also write weights.pt and lifter.pt")
    p.add_argument("--project-top1", action="store_true", help="the top-1's pose_2d is its projection too")
    p.add_argument("--mean-top1", action="store_true", help="the top-1 is the score-weighted mean of all")
    p.add_argument("--retarget-mocap", nargs="+", type=source_arg,
                   help="set the poses' segment lengths to this MoCap library's medians")
    p.add_argument("--metrics-from", type=Path, help="a model folder whose card's metrics the card keeps")
    p.add_argument("--metrics-3d", type=Path, help="a JSON of 3D figures, kept in the card's metrics")
    return p


def card_metrics(metrics_from: Path | None, metrics_3d: Path | None) -> dict | None:
    """The metrics of another card (the same image network's 2D figures), plus 3D figures from a JSON file."""
    if metrics_from is None and metrics_3d is None:
        return None
    metrics = dict(load_model_card(metrics_from)["metrics"]) if metrics_from is not None else {}
    if metrics_3d is not None:
        metrics[HELDOUT_3D_KEY] = json.loads(Path(metrics_3d).read_text())
    return metrics


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    lengths = None if args.retarget_mocap is None else library_segment_lengths(args.retarget_mocap).round(1).tolist()
    card = export_lifted(args.checkpoint, args.lifter, args.out, args.alpha, args.flip_test, args.zoom,
                         args.model_id, args.weights, not args.project_top1,
                         card_metrics(args.metrics_from, args.metrics_3d), lengths, args.mean_top1)
    print(f"wrote {args.out} (version {card['version']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
