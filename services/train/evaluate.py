"""The ``eval`` command: a model (ONNX, as shipped, or a torch checkpoint) or a baseline (mean pose,
BlazePose) on the split of some shards and on a real image set in LSP format.

The predictors are in ``predictors``, the metrics and their table in
``evaluation``. A real image set is cropped with the DESIGN normalisation box
of its ground-truth 2D pose (``shared.crops``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from services.train.checkpoint import load_checkpoint
from services.train.data import resolve_shards
from services.train.evaluation import counting_misses, evaluate_pool, evaluate_shards, format_table
from services.train.labels import read_labels
from services.train.predictors import (MeanPosePredictor, MediaPipePredictor, OnnxPredictor, Predictor,
                                       TorchPredictor)
from services.train.runtime import resolve_device
from shared.errors import DataSourceError, InvalidInputError
from shared.modelcard import WEIGHTS_NAME
from shared.shards import write_json_atomic
from shared.sources import load_pool, read_id_list


def mean_pose_baseline(model_dir: Path | None, checkpoint: Path | None, shards: Sequence[Path],
                       baseline_shards: Sequence[Path], val_fraction: float) -> MeanPosePredictor:
    """The mean pose of the checkpoint's training split, else of the train split of ``baseline_shards``,
    else the one in ``model_dir``'s weights.pt, else of ``shards``."""
    source = baseline_shards or shards  # without a checkpoint, the shards that give the mean pose
    mean_from = checkpoint
    if mean_from is None and not baseline_shards and model_dir is not None:
        mean_from = Path(model_dir) / WEIGHTS_NAME if (Path(model_dir) / WEIGHTS_NAME).is_file() else None
    if mean_from is not None:
        mean = load_checkpoint(mean_from)["mean_pose"]
        return MeanPosePredictor(np.asarray(mean["pose_2d"]), np.asarray(mean["pose_3d"]))
    if source:
        labels = read_labels(resolve_shards(source), "train", val_fraction)
        if not len(labels.ids):
            raise DataSourceError(str(source[0]), "no training sample for the mean-pose baseline")
        return MeanPosePredictor(labels.poses_2d.mean(0), labels.poses_3d.mean(0))
    raise InvalidInputError("the mean-pose baseline needs a checkpoint or training shards")


def requested_predictors(model_dir: Path | None, checkpoint: Path | None, baseline: bool, mediapipe: bool,
                         device: str, mean_pose: dict) -> list[Predictor]:
    """The predictors ``run_eval`` was asked for, in its order; mean_pose: ``mean_pose_baseline``'s arguments."""
    predictors: list[Predictor] = []
    if model_dir is not None:
        predictors.append(OnnxPredictor(model_dir))
    if checkpoint is not None:
        predictors.append(TorchPredictor.from_checkpoint(checkpoint, device=str(resolve_device(device))))
    if baseline:
        predictors.append(mean_pose_baseline(model_dir, checkpoint, **mean_pose))
    if mediapipe:
        predictors.append(MediaPipePredictor())
    if not predictors:
        raise InvalidInputError("nothing to evaluate: give a model directory, a checkpoint or a baseline")
    return predictors


def run_eval(model_dir: Path | None = None, checkpoint: Path | None = None, baseline: bool = False,
             shards: Sequence[Path] = (), split: str = "val", val_fraction: float = 0.05,
             lsp: Path | None = None, include_ids: Path | None = None, out: Path | None = None,
             batch_size: int = 32, k: int | None = None, device: str = "auto", mediapipe: bool = False,
             baseline_shards: Sequence[Path] = (), exclude_ids: Path | None = None) -> dict:
    """The ``eval`` command: every requested predictor on every requested data set.

    Predictors: the ONNX model in ``model_dir``, the torch ``checkpoint``,
    with ``baseline`` the mean pose (``mean_pose_baseline``), and with
    ``mediapipe`` MediaPipe BlazePose (``MediaPipePredictor``; its summaries
    add "no_detection", the crops where it found no person). Data: the
    ``split`` of ``shards`` and the LSP-format folder ``lsp`` (restricted to
    the ids of the ``include_ids`` JSON file when given, without those of
    ``exclude_ids``: e.g. every photo but the held-out ones). Returns
    {"results": {"{data}/{predictor}": summary}, "table": str}; writes it to
    ``out`` as JSON when given.
    """
    predictors = requested_predictors(model_dir, checkpoint, baseline, mediapipe, device, {
        "shards": shards, "baseline_shards": baseline_shards, "val_fraction": val_fraction})
    if not shards and lsp is None:
        raise InvalidInputError("no data to evaluate on: give shard directories and/or an LSP folder")
    if exclude_ids is not None and lsp is None:
        raise InvalidInputError("exclude_ids leaves photos out of an LSP folder: give one", field="exclude_ids")
    ids = read_id_list(include_ids) if include_ids is not None else None
    results: dict[str, dict] = {}
    if shards:
        found = resolve_shards(shards)
        for p in predictors:
            results[f"shards:{split}/{p.name}"] = counting_misses(
                p, lambda: evaluate_shards(p, found, split, val_fraction, batch_size, ids, k))
    if lsp is not None:
        pool = load_pool([("lsp", Path(lsp))], mirror=False,
                         exclude_ids=read_id_list(exclude_ids) if exclude_ids is not None else None)
        for p in predictors:
            summary = counting_misses(p, lambda: evaluate_pool(p, pool, ids, batch_size, k))
            summary["pool_stats"] = dict(pool.stats)  # what the loader's annotation filters dropped
            results[f"lsp:{Path(lsp).name}/{p.name}"] = summary
    report = {"results": results, "table": format_table(results)}
    if out is not None:
        write_json_atomic(out, report)
    return report
