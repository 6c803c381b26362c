"""The held-out-subject 3D evaluation: a model and two fixed poses on a held-out shard, and the leak check.

The shard (``services.synth.heldout``) shows one MoCap subject that training
never saw, pasted from photos that training never saw; its labels carry the
exact 3D pose. Every answer is scored by ``shared.pose3d`` over the 14 joints:
PA-MPJPE, MPJPE pelvis-centred and MPJPE as answered (torso-centred), each for
the top-1 hypothesis, the best of 5 and the best of all k, with the joint
groups, the mean error by rank and the median segment lengths; the top-1's
global rotation against the truth and its error without it
(``pose3d.global_rotation``); and the top-1 2D error (px in the 220 box, over
the 13 evaluated joints).

Baselines, scored the same way (one hypothesis each, the same for every image):
- ``upright-mean-pose``: the mean of the training MoCap library
  (``mocap.build_library``: torso-centred, hips along x, facing the camera at
  azimuth 0), seen from azimuth 0 and elevation 0: a person standing upright,
  facing the camera. Its PA-MPJPE is the number to beat, and every answer is
  compared with it sample by sample (``pose3d.paired_comparison``).
- ``training-mean-pose``: the mean camera-frame pose of the training shards
  (the model's own ``mean_pose``).
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.common.cli import source_arg
from services.train.checkpoint import load_checkpoint
from services.train.data import resolve_shards
from services.train.labels import read_labels
from services.train.predictors import OnnxPredictor, TorchPredictor
from shared.camera import DISTANCE_RANGE_MM, view_pose
from shared.errors import DataSourceError, InvalidInputError
from shared.metrics import mean_visible_error, pa_mpjpe, pose_2d_error
from shared.mocap import build_library, source_prefix
from shared.modelcard import WEIGHTS_NAME
from shared.pose3d import (ALIGNMENTS, ROTATION_AXES, global_rotation, paired_comparison, per_sample_errors,
                           summarise_hypotheses)
from shared.shards import decode_jpeg, iter_shard, list_shards, write_json_atomic
from shared.skeleton import NUM_JOINTS
from shared.sources import base_id

#: The answer every other one is compared with, sample by sample.
REFERENCE = "upright-mean-pose"
TRAINING_MEAN = "training-mean-pose"
#: The "best of k" oracles reported besides best of all.
BEST_OF = (5,)


@dataclass
class HeldoutLabels:
    """The ground truth of a held-out shard folder, in reading order.

    pose_3d: (N, 14, 3) mm, camera frame, torso-centred; pose_2d: (N, 14, 2)
    px in the 220 box; mocap_ids: N MoCap sequence ids; photo_ids: the base
    ids of the photos pasted into the images.
    """

    pose_3d: np.ndarray
    pose_2d: np.ndarray
    mocap_ids: list[str]
    photo_ids: set[str]


def shard_files(folder: str | os.PathLike) -> list[Path]:
    """The shards of a held-out folder; DataSourceError when there are none."""
    shards = list_shards(folder)
    if not shards:
        raise DataSourceError(str(folder), "holds no shard")
    return shards


def read_heldout_labels(folder: str | os.PathLike) -> HeldoutLabels:
    """The labels of every sample of the folder's shards, without decoding images."""
    p3, p2, mocap, photos = [], [], [], set()
    for shard in shard_files(folder):
        for _, _, label in iter_shard(shard):
            p3.append(label["pose_3d"])
            p2.append(label["pose_2d"])
            mocap.append(label["mocap"]["id"])
            photos.update(base_id(i) for i in label["source_ids"])
    n = len(p3)
    return HeldoutLabels(np.array(p3, np.float64).reshape(n, NUM_JOINTS, 3),
                         np.array(p2, np.float64).reshape(n, NUM_JOINTS, 2), mocap, photos)


def image_batches(folder: str | os.PathLike, batch_size: int) -> Iterator[np.ndarray]:
    """The folder's images in reading order, as network inputs (B, 3, 220, 220) float32 RGB 0..255."""
    batch: list[np.ndarray] = []
    for shard in shard_files(folder):
        for _, jpeg, _ in iter_shard(shard):
            batch.append(decode_jpeg(jpeg)[:, :, ::-1].transpose(2, 0, 1))
            if len(batch) == batch_size:
                yield np.stack(batch).astype(np.float32)
                batch = []
    if batch:
        yield np.stack(batch).astype(np.float32)


def predict_heldout(predictor, folder: str | os.PathLike, batch_size: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """A predictor's answers for the folder's images: (poses_3d (N, T, 14, 3) mm, poses_2d (N, T, 14, 2) px)."""
    outs = [predictor.predict(images) for images in image_batches(folder, batch_size)]
    return (np.concatenate([o["poses_3d"] for o in outs]).astype(np.float64),
            np.concatenate([o["poses_2d"] for o in outs]).astype(np.float64))


def upright_pose(library_poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mean library pose standing upright in front of the camera.

    library_poses: (M, 14, 3) mm, world frame (z up), as ``build_library``
    aligns them (torso-centred, facing the camera at azimuth 0). Returns
    (pose_3d (14, 3) mm camera frame torso-centred, pose_2d (14, 2) px in its
    220 box) of the mean seen from azimuth 0, elevation 0, at the middle of
    the synthesis distances.
    """
    mean = np.asarray(library_poses, np.float64).mean(axis=0)
    pose_3d, pose_2d, _ = view_pose(mean, 0.0, 0.0, float(np.mean(DISTANCE_RANGE_MM)))
    return pose_3d, pose_2d


def fixed_answers(pose_3d: np.ndarray, pose_2d: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """One pose answered for all n images: ((n, 1, 14, 3), (n, 1, 14, 2))."""
    return (np.broadcast_to(np.asarray(pose_3d, np.float64), (n, 1, NUM_JOINTS, 3)),
            np.broadcast_to(np.asarray(pose_2d, np.float64), (n, 1, NUM_JOINTS, 2)))


def score_answers(answers: dict[str, tuple[np.ndarray, np.ndarray]], truth: HeldoutLabels,
                  reference: str = REFERENCE) -> dict:
    """Every answer's summary, and each one's top-1 compared with ``reference`` sample by sample.

    answers: {name: (poses_3d (N, T, 14, 3) mm, poses_2d (N, T, 14, 2) px)}.
    Returns {"results": {name: ``summarise_hypotheses`` + "pose_2d_px" (top-1,
    13 joints), "pa_mpjpe_13_top1" (the top-1 PA-MPJPE over the paper's 13
    joints, aligned on them), "rotation_top1" (``global_rotation``) and
    "per_sample_top1" ({alignment: N floats})}, "paired": {name:
    {alignment: ``paired_comparison`` against reference}} (when reference is
    among the answers)}.
    """
    results, top1 = {}, {}
    visible = np.ones(truth.pose_2d.shape[:2], bool)
    for name, (p3, p2) in answers.items():
        summary = summarise_hypotheses(p3, truth.pose_3d, ks=BEST_OF)
        summary["pose_2d_px"] = mean_visible_error(pose_2d_error(p2[:, 0], truth.pose_2d, visible))
        summary["pa_mpjpe_13_top1"] = float(pa_mpjpe(p3[:, 0], truth.pose_3d).mean())
        summary["rotation_top1"] = global_rotation(p3[:, 0], truth.pose_3d)
        top1[name] = per_sample_errors(p3, truth.pose_3d)
        summary["per_sample_top1"] = {a: [round(float(v), 3) for v in e] for a, e in top1[name].items()}
        results[name] = summary
    paired = {}
    if reference in top1:
        paired = {name: {a: paired_comparison(e[a], top1[reference][a]) for a in ALIGNMENTS}
                  for name, e in top1.items() if name != reference}
    return {"results": results, "paired": paired, "reference": reference}


def check_held_out(truth: HeldoutLabels, subject: tuple[str, Path], training_mocap: Sequence[tuple[str, Path]] = (),
                   training_shards: Sequence[Path] = (), photo_ids: set[str] | None = None) -> dict[str, int]:
    """Prove that neither the held-out subject's poses nor the shard's photos are in training.

    subject: the held-out MoCap source (format, path), e.g. ("h36m", .../S9.npz).
    training_mocap: the sources the training library is built from; none may
    be the subject or a folder holding it. training_shards: shard folders of
    the training data (synthetic or lifted): no sample may come from the
    subject's sequences or use one of the held-out shard's photos. photo_ids:
    the photos the shard may use (e.g. the held-out list): every photo in the
    shard must be one of them. Returns the counts checked; raises
    InvalidInputError naming the first leak.
    """
    fmt, path = subject[0], Path(subject[1]).resolve()
    prefix = source_prefix(fmt, path) + "/"
    if not all(m.startswith(prefix) for m in truth.mocap_ids):
        raise InvalidInputError(f"the held-out shard holds poses of other sequences than {prefix}*")
    if photo_ids is not None and not truth.photo_ids <= photo_ids:
        raise InvalidInputError(f"the held-out shard uses {len(truth.photo_ids - photo_ids)} photos outside the "
                                f"held-out list, e.g. {sorted(truth.photo_ids - photo_ids)[:3]}")
    for tfmt, tpath in training_mocap:
        tpath = Path(tpath).resolve()
        if tfmt == fmt and (tpath == path or tpath in path.parents):
            raise InvalidInputError(f"the training MoCap {tfmt}:{tpath} holds the held-out subject {path.name}")
    counts: Counter = Counter(heldout_samples=len(truth.mocap_ids), heldout_photos=len(truth.photo_ids))
    for folder in training_shards:
        for shard in list_shards(folder):
            for key, _, label in iter_shard(shard, counts):
                counts["training_samples"] += 1
                if str(label.get("mocap", {}).get("id", "")).startswith(prefix):
                    raise InvalidInputError(f"training sample {shard.name}/{key} shows the held-out subject "
                                            f"({label['mocap']['id']})")
                shared_photos = truth.photo_ids & {base_id(i) for i in label.get("source_ids", [])}
                if shared_photos:
                    raise InvalidInputError(f"training sample {shard.name}/{key} uses held-out photos "
                                            f"{sorted(shared_photos)[:3]}")
    return dict(counts)


def library_poses(sources: Sequence[tuple[str, Path]]) -> np.ndarray:
    """(M, 14, 3) mm: the training library of MoCap sources (``build_library``, the 5 cm rule)."""
    return build_library(list(sources)).poses


def training_mean_pose(model_dir: Path | None, checkpoint: Path | None, baseline_shards: Sequence[Path],
                       val_fraction: float) -> tuple[np.ndarray, np.ndarray] | None:
    """(pose_3d (14, 3) mm, pose_2d (14, 2) px): the training shards' mean pose, from the checkpoint, else
    the model folder's weights.pt, else the train split of ``baseline_shards``; None when none is given."""

    source = checkpoint
    if source is None and model_dir is not None and (Path(model_dir) / WEIGHTS_NAME).is_file():
        source = Path(model_dir) / WEIGHTS_NAME
    if source is not None:
        mean = load_checkpoint(source)["mean_pose"]
        return np.asarray(mean["pose_3d"], np.float64), np.asarray(mean["pose_2d"], np.float64)
    if baseline_shards:
        labels = read_labels(resolve_shards(baseline_shards), "train", val_fraction)
        if not len(labels.ids):
            raise DataSourceError(str(baseline_shards[0]), "no training sample for the mean-pose baseline")
        return labels.poses_3d.mean(0).astype(np.float64), labels.poses_2d.mean(0).astype(np.float64)
    return None


def run_heldout_eval(folder: Path, model_dir: Path | None = None, checkpoint: Path | None = None,
                     baseline_shards: Sequence[Path] = (), upright_mocap: Sequence[tuple[str, Path]] = (),
                     val_fraction: float = 0.05, batch_size: int = 32, device: str = "cpu",
                     out: Path | None = None) -> dict:
    """``eval --heldout-3d``: the model folder, the checkpoint and the baselines on the held-out shard.

    The upright pose needs ``upright_mocap`` (the training MoCap sources); the
    training mean pose comes from ``training_mean_pose``. Returns the
    ``score_answers`` report plus "table" and "shard"; writes it to ``out``
    as JSON when given.
    """

    truth = read_heldout_labels(folder)
    n = len(truth.mocap_ids)
    predictors = ([OnnxPredictor(model_dir)] if model_dir is not None else []) + (
        [TorchPredictor.from_checkpoint(checkpoint, device=device)] if checkpoint is not None else [])
    answers = {p.name: predict_heldout(p, folder, batch_size) for p in predictors}
    mean = training_mean_pose(model_dir, checkpoint, baseline_shards, val_fraction)
    if mean is not None:
        answers[TRAINING_MEAN] = fixed_answers(*mean, n)
    if upright_mocap:
        answers[REFERENCE] = fixed_answers(*upright_pose(library_poses(upright_mocap)), n)
    if not answers:
        raise InvalidInputError("nothing to evaluate on the held-out shard: give a model, a checkpoint, "
                                "baseline shards or the training MoCap")
    report = score_answers(answers, truth)
    report["shard"] = str(folder)
    report["table"] = format_heldout_table(report)
    if out is not None:
        write_json_atomic(out, report)
    return report


def _cell(value: float, width: int = 8) -> str:
    return f"{value:{width}.1f}" if np.isfinite(value) else f"{'-':>{width}}"


def format_heldout_table(report: dict) -> str:
    """The held-out report as text: the main table, the paired comparison, ranks, joint groups, segments."""
    results = report["results"]
    name_w = max(30, *map(len, results)) + 1
    head = f"{'answer':<{name_w}}{'k':>4} |" + "|".join(
        f"{a:^26}" for a in ("PA-MPJPE", "MPJPE pelvis-centred", "MPJPE torso-centred")) + f"|{'2D px':>8}"
    sub = f"{'':<{name_w}}{'':>4} |" + "|".join(f"{'top1':>8}{'best5':>8}{'best-k':>8}  " for _ in ALIGNMENTS) + "|"
    n = next(iter(results.values()))["samples"]
    lines = [f"3D on the held-out subject: {n} images, mm over the 14 joints (best-k: the oracle among all k)",
             head, sub, "-" * len(head)]
    for name, s in results.items():
        cells = "|".join("".join(_cell(s[a].get(c, {}).get("all", float("nan")))
                                 for c in ("top1", "best_of_5", "best_of_all")) + "  " for a in ALIGNMENTS)
        lines.append(f"{name:<{name_w}}{s['k']:>4} |{cells}|{_cell(s['pose_2d_px'])}")
    lines.append("top-1 PA-MPJPE over the 13 joints of the paper (all but the neck): " + "; ".join(
        f"{name} {s['pa_mpjpe_13_top1']:.1f}" for name, s in results.items()))
    lines.append("top-1 turned from the truth (the rigid fit: median |angle| in degrees about the image's vertical "
                 "axis, its horizontal axis, the optical axis, and whole), and the MPJPE left after that fit:")
    for name, s in results.items():
        r = s["rotation_top1"]
        lines.append(f"  {name}: " + ", ".join(f"{a} {r[a]:.1f}" for a in (*ROTATION_AXES, "whole"))
                     + f"; MPJPE rigidly aligned {r['mpjpe_rigid']:.1f}")
    for name, by in report["paired"].items():
        lines.append(f"{name} against {report['reference']}, top-1 sample by sample (negative: better): " + "; ".join(
            f"{a} {p['mean_difference']:+.1f} ± {p['standard_error']:.1f} mm, wins {100 * p['share_won']:.1f} %"
            for a, p in by.items()))
    for name, s in results.items():
        if s["k"] > 1:
            lines.append(f"{name} by rank 1..{len(s['pa_mpjpe']['by_rank'])}: " + "; ".join(
                f"{a} " + " ".join(f"{v:.1f}" for v in s[a]["by_rank"]) + f" (best of all at rank "
                f"{s[a]['best_rank']:.1f} on average)" for a in ALIGNMENTS[:2]))
    lines += _groups_table(results, name_w) + _segments_table(results, name_w)
    return "\n".join(lines)


def _groups_table(results: dict, name_w: int) -> list[str]:
    groups = list(next(iter(results.values()))["pa_mpjpe"]["top1"])
    lines = ["top-1 by joint group (mm): PA-MPJPE / MPJPE pelvis-centred",
             f"{'answer':<{name_w}}" + "".join(f"{g:>14}" for g in groups)]
    for name, s in results.items():
        lines.append(f"{name:<{name_w}}" + "".join(
            f"{s['pa_mpjpe']['top1'][g]:>7.1f}/{s['mpjpe_pelvis']['top1'][g]:<6.1f}" for g in groups))
    return lines


def _segments_table(results: dict, name_w: int) -> list[str]:
    first = next(iter(results.values()))["segments_mm"]
    names = list(first["truth"])
    lines = ["median segment lengths (mm): the truth, then each answer's top-1, best of 5 and of all (by PA-MPJPE)",
             f"{'':<{name_w + 9}}" + "".join(f"{s:>15}" for s in names),
             f"{'truth':<{name_w + 9}}" + "".join(f"{first['truth'][s]:>15.0f}" for s in names)]
    for name, summary in results.items():
        choices = (("top1", "top1"), ("best_of_5", "best5"), ("best_of_all", "best-k")) if summary["k"] > 1 else (
            ("top1", "top1"),)
        for which, short in choices:
            if which not in summary["segments_mm"]:
                continue
            label = f"{name} [{short}]"
            lines.append(f"{label:<{name_w + 9}}" + "".join(f"{summary['segments_mm'][which][s]:>15.0f}"
                                                            for s in names))
    return lines


def add_heldout_options(parser) -> None:
    """The ``eval`` options of the held-out-subject 3D evaluation."""

    parser.add_argument("--heldout-3d", type=Path, metavar="DIR",
                        help="a held-out-subject shard folder (services.synth.heldout): the 3D evaluation")
    parser.add_argument("--upright-mocap", type=source_arg, nargs="+", default=[], metavar="FORMAT:PATH",
                        help="the training MoCap sources, whose mean pose upright is the 3D baseline to beat")
    parser.add_argument("--heldout-3d-out", type=Path, metavar="FILE", help="write the 3D results as JSON here")


def run_heldout_from_args(args: dict, device: str) -> dict:
    """``run_heldout_eval`` with the parsed ``eval`` options (``device`` already resolved)."""
    return run_heldout_eval(args["heldout_3d"], args["model"], args["checkpoint"], args["baseline_shards"],
                            args["upright_mocap"], args.get("val_fraction", 0.05),
                            args.get("eval_batch_size", 32), device, args["heldout_3d_out"])
