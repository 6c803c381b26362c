"""The metrics tables of an evaluation: predictions against ground truth, summaries and their text table.

Metrics (``shared.metrics``): the 2D error in px of the 220x220 box over the
visible joints among the 13 evaluated, overall and per joint group (the
paper's Table 4 order); MPJPE and PA-MPJPE in mm where a 3D ground truth
exists (shards); and, where the ground-truth class is known (a checkpoint on
shards), the class accuracy. Each pose error is given for the top-1
hypothesis and for the best-of-k oracle: per sample, the hypothesis among
the first k with the smallest error of that metric.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np
import torch

from services.train.config import POSE_2D_WEIGHT
from services.train.data import ShardStream, make_loader
from services.train.graph import ExportGraph
from services.train.losses import batch_loss
from services.train.models import PoseNet, join_heads
from services.train.predictors import Predictor, answer_arrays
from shared.clustering import PoseClasses
from shared.crops import crop_pool_entries
from shared.errors import DataSourceError, InvalidInputError
from shared.metrics import (GROSS_ERROR_PX, best_of_k, error_profile, group_errors, mean_visible_error, mpjpe, pa_mpjpe,
                            pose_2d_error, sides_oracle_error)
from shared.modelcard import MAX_TOP_K
from shared.skeleton import EVAL_JOINTS, JOINT_GROUPS
from shared.sources import Pool


class Evaluation:
    """Accumulates predictions against ground truth, then ``summary()``.

    k: hypotheses the oracle may choose among (None: all the predictor gives).
    """

    def __init__(self, k: int | None = None) -> None:
        self.k = k
        self.err_2d: list[np.ndarray] = []
        self.sides_oracle: list[np.ndarray] = []
        self.err_2d_oracle: list[np.ndarray] = []
        self.mpjpe: list[np.ndarray] = []
        self.mpjpe_oracle: list[np.ndarray] = []
        self.pa: list[np.ndarray] = []
        self.pa_oracle: list[np.ndarray] = []
        self.correct: list[np.ndarray] = []
        self.correct_k: list[np.ndarray] = []
        self.top_k_seen = 0

    def add(self, out: dict[str, np.ndarray], gt_2d: np.ndarray, visible: np.ndarray,
            gt_3d: np.ndarray | None = None, gt_class: np.ndarray | None = None) -> None:
        """One batch: out = predictor answers; gt_2d (B, 14, 2) px; visible (B, 14);
        gt_3d (B, 14, 3) mm or None; gt_class (B,) or None."""
        k = min(self.k or out["poses_2d"].shape[1], out["poses_2d"].shape[1])
        self.top_k_seen = max(self.top_k_seen, k)
        p2, p3 = out["poses_2d"][:, :k], out["poses_3d"][:, :k]
        rows = np.arange(len(gt_2d))
        # (B, k, 14) per joint per hypothesis.
        e2 = pose_2d_error(p2, np.repeat(gt_2d[:, None], k, 1), np.repeat(visible[:, None], k, 1))
        self.err_2d.append(e2[:, 0])
        self.sides_oracle.append(sides_oracle_error(p2[:, 0], gt_2d, visible))
        with np.errstate(invalid="ignore"):  # a sample with no visible joint gives NaN (never chosen)
            sel = e2[..., list(EVAL_JOINTS)]
            per_hyp = np.nansum(sel, axis=-1) / np.count_nonzero(~np.isnan(sel), axis=-1)
        self.err_2d_oracle.append(e2[rows, best_of_k(per_hyp)] if len(rows) else e2[:, 0])
        if gt_3d is not None:
            g3 = np.repeat(gt_3d[:, None], k, 1)
            m, pa = mpjpe(p3, g3), pa_mpjpe(p3, g3)
            self.mpjpe.append(m[:, 0])
            self.pa.append(pa[:, 0])
            self.mpjpe_oracle.append(m[rows, best_of_k(m)])
            self.pa_oracle.append(pa[rows, best_of_k(pa)])
        if gt_class is not None:
            ids = out["class_ids"][:, :k]
            self.correct.append(ids[:, 0] == gt_class)
            self.correct_k.append((ids == gt_class[:, None]).any(axis=1))

    def add_batch(self, out: dict[str, np.ndarray], batch: dict, with_classes: bool = False) -> None:
        """``add`` with the ground truth of a shard-stream batch (dict of tensors)."""
        self.add(out, batch["pose_2d"].numpy(), batch["visible"].numpy(), batch["pose_3d"].numpy(),
                 batch["label"].numpy() if with_classes else None)

    def summary(self) -> dict:
        """{"samples", "k", "pose_2d_px": {"top1": groups, "oracle": groups}, "pose_2d_profile" (of
        the top-1 answer: ``error_profile``, and "sides_oracle": its mean error with its sides set
        right by the annotation, ``sides_oracle_error``), and where known "mpjpe_mm", "pa_mpjpe_mm"
        ({"top1", "oracle"}) and "class_accuracy"}."""
        n = sum(len(e) for e in self.err_2d)
        result: dict = {"samples": n, "k": self.top_k_seen}
        if n == 0:
            return result
        top1 = np.concatenate(self.err_2d)
        result["pose_2d_px"] = {"top1": group_errors(top1), "oracle": group_errors(np.concatenate(self.err_2d_oracle))}
        result["pose_2d_profile"] = {**error_profile(top1),
                                     "sides_oracle": mean_visible_error(np.concatenate(self.sides_oracle))}
        if self.mpjpe:
            result["mpjpe_mm"] = {"top1": float(np.concatenate(self.mpjpe).mean()),
                                  "oracle": float(np.concatenate(self.mpjpe_oracle).mean())}
            result["pa_mpjpe_mm"] = {"top1": float(np.concatenate(self.pa).mean()),
                                     "oracle": float(np.concatenate(self.pa_oracle).mean())}
        if self.correct:
            result["class_accuracy"] = {"top1": float(np.concatenate(self.correct).mean()),
                                        "top_k": float(np.concatenate(self.correct_k).mean())}
        return result


def images_to_input(images: torch.Tensor | np.ndarray) -> np.ndarray:
    """(B, 3, 220, 220) uint8 RGB (as the shard stream gives) -> float32 0..255."""
    return np.asarray(images, dtype=np.float32)


def evaluate_batches(predictor: Predictor, batches: Iterable[dict], k: int | None = None,
                     with_classes: bool = False, max_batches: int | None = None) -> dict:
    """Run a predictor over batches of the shard stream (dicts of tensors); returns the summary."""
    ev = Evaluation(k)
    for i, batch in enumerate(batches):
        if max_batches is not None and i >= max_batches:
            break
        ev.add_batch(predictor.predict(images_to_input(batch["image"])), batch, with_classes)
    return ev.summary()


def read_metrics(path: str | os.PathLike) -> dict:
    """The results of an ``eval`` JSON file (for the model card's metrics)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise DataSourceError(str(path), f"unreadable metrics file: {e}") from e
    if not isinstance(data, dict):
        raise DataSourceError(str(path), "expected a JSON object")
    return data.get("results", data)


def evaluate_shards(predictor: Predictor, shards: Sequence[Path], split: str = "val", val_fraction: float = 0.05,
                    batch_size: int = 32, include_ids: set[str] | None = None, k: int | None = None) -> dict:
    """Evaluate on the samples of a split of some shards (no augmentation)."""
    stream = ShardStream(shards, split=split, val_fraction=val_fraction,
                         classes=getattr(predictor, "classes", None), include_ids=include_ids)
    summary = evaluate_batches(predictor, make_loader(stream, batch_size, 0, drop_last=False), k,
                               with_classes=getattr(predictor, "classes", None) is not None)
    summary["skipped"] = stream.error_counts()
    return summary


def evaluate_pool(predictor: Predictor, pool: Pool, include_ids: set[str] | None = None, batch_size: int = 32,
                  k: int | None = None) -> dict:
    """Evaluate 2D errors on a real annotated image set (e.g. LSP), one crop per entry."""
    chosen = [i for i, pid in enumerate(pool.ids) if include_ids is None or pid in include_ids]
    if include_ids is not None and not chosen:
        example = next(iter(include_ids), "")
        raise InvalidInputError(f"none of the {len(include_ids)} requested ids (e.g. {example!r}) is in the "
                                f"image set (whose ids look like {pool.ids[0]!r})" if len(pool) else
                                "the image set is empty")
    ev = Evaluation(k)
    skipped = 0
    for start in range(0, len(chosen), batch_size):
        images, gts, vis, missed = crop_pool_entries(pool, chosen[start:start + batch_size])
        skipped += missed
        if len(images):
            ev.add(predictor.predict(images), gts, vis)
    summary = ev.summary()
    summary["skipped"] = {"too_few_visible_joints": skipped}
    return summary


def format_table(results: dict[str, dict]) -> str:
    """A text table of summaries: one row per (evaluation, top1|oracle)."""
    groups = list(JOINT_GROUPS) + ["all"]
    labels = {(name, which): f"{name} [{which if which == 'top1' else 'best-of-' + str(s.get('k'))}]"
              for name, s in results.items() for which in ("top1", "oracle")}
    w = max([34, *map(len, labels.values())]) + 1
    head = f"{'evaluation':<{w}}{'n':>6}  " + "".join(f"{g:>10}" for g in groups) + f"{'MPJPE':>10}{'PA-MPJPE':>10}"
    lines = [f"2D error: px in the 220 box over visible joints ({len(EVAL_JOINTS)} evaluated); 3D: mm", head,
             "-" * len(head)]

    def cell(v) -> str:
        return f"{v:10.2f}" if isinstance(v, float) and np.isfinite(v) else f"{'-':>10}"

    for name, s in results.items():
        for which in ("top1", "oracle"):
            g = s.get("pose_2d_px", {}).get(which, {})
            row = f"{labels[name, which]:<{w}}{s.get('samples', 0):>6}  " + "".join(cell(g.get(x)) for x in groups)
            row += cell(s.get("mpjpe_mm", {}).get(which)) + cell(s.get("pa_mpjpe_mm", {}).get(which))
            lines.append(row)
        if "pose_2d_profile" in s:
            prof = s["pose_2d_profile"]
            lines.append(f"{'':<{w}}top-1 2D: median {prof['median']:.2f} px, p90 {prof['p90']:.2f}; "
                         f"{100 * prof['gross_share']:.1f} % of the joints off by over {GROSS_ERROR_PX:g} px hold "
                         f"{100 * prof['gross_error_share']:.1f} % of the error; "
                         f"with its sides set right by the annotation {prof['sides_oracle']:.2f} px")
        if "class_accuracy" in s:
            acc = s["class_accuracy"]
            lines.append(f"{'':<{w}}class accuracy: top-1 {acc['top1']:.3f}, top-{s['k']} {acc['top_k']:.3f}")
        if "no_detection" in s:
            lines.append(f"{'':<{w}}no person found in {s['no_detection']} of {s.get('samples', 0)} crops "
                         "(scored as all joints at the crop centre)")
    return "\n".join(lines)


def counting_misses(predictor: Predictor, evaluate: Callable[[], dict]) -> dict:
    """The summary ``evaluate()`` returns, plus "no_detection" (the misses during
    this call) for a predictor that counts them."""
    before = getattr(predictor, "no_detection", None)
    summary = evaluate()
    if before is not None:
        summary["no_detection"] = predictor.no_detection - before
    return summary


@torch.no_grad()
def validate(net: PoseNet, classes: PoseClasses | None, loader, device: torch.device, max_batches: int,
             top_k: int = MAX_TOP_K, pose_2d_weight: float = POSE_2D_WEIGHT, heatmap_weight: float = 0.0) -> dict:
    """Loss and pose metrics (``Evaluation``) on at most ``max_batches`` validation batches."""
    was_training = net.training
    net.eval()
    if classes is not None:
        graph = ExportGraph(net, torch.from_numpy(classes.means_3d), torch.from_numpy(classes.means_2d), top_k)
    else:
        graph = ExportGraph(net)
    graph.to(device)  # the class means, beside the net
    losses: list[float] = []
    ev = Evaluation()
    for i, batch in enumerate(loader):  # one forward pass per batch serves the loss and the answers
        if i >= max_batches:
            break
        images = batch["image"].to(device, non_blocking=True).float()
        out, heatmaps = net(images, heatmaps=True)
        losses.append(float(batch_loss(net, net.head_type, batch, device, pose_2d_weight, join_heads(out, heatmaps),
                                       heatmap_weight=heatmap_weight, heatmaps=heatmaps)[0]))
        ev.add_batch(answer_arrays(graph.answer(out, heatmaps, images)), batch, with_classes=classes is not None)
    summary = ev.summary()
    net.train(was_training)
    if losses:
        summary["loss"] = float(np.mean(losses))
    return summary
