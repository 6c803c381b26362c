"""Evaluate a model (ONNX, as shipped, or a torch checkpoint) or a baseline (mean pose, BlazePose).

Metrics (``shared.metrics``): the 2D error in px of the 220x220 box over the
visible joints among the 13 evaluated, overall and per joint group (the
paper's Table 4 order); MPJPE and PA-MPJPE in mm where a 3D ground truth
exists (shards); and, where the ground-truth class is known (a checkpoint on
shards), the class accuracy. Each pose error is given for the top-1
hypothesis and for the best-of-k oracle: per sample, the hypothesis among
the first k with the smallest error of that metric.

Data: the samples of a split of some shards, or a real image set in LSP
format, cropped with the normalisation box (docs/design.md) of its ground-truth 2D
pose (so the crop is the box the model was trained on, and the ground truth
maps into the same 220 frame as the prediction).

Every predictor takes (B, 3, 220, 220) float32 RGB 0..255 and answers the
four outputs of the model-card contract (``shared.modelcard``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from shared.camera import CROP_SIZE, apply_affine, box_to_crop_affine, crop_to_box, normalisation_box
from shared.errors import DataSourceError, InvalidInputError, ShapeError
from shared.metrics import (GROSS_ERROR_PX, best_of_k, error_profile, group_errors, mean_visible_error, mpjpe, pa_mpjpe,
                            pose_2d_error, sides_oracle_error)
from shared.modelcard import MAX_TOP_K, ONNX_NAME, OUTPUT_NAMES, WEIGHTS_NAME, load_model_card
from shared.skeleton import COCO_KEYPOINTS, EVAL_JOINTS, JOINT_GROUPS, NUM_JOINTS
from shared.sources import Pool, coco_to_lsp, pool_image, read_id_list
from services.train.data import ShardStream, make_loader


class Predictor(Protocol):
    """Anything that answers the model-card outputs for a batch of 220 crops."""

    name: str
    top_k: int

    def predict(self, images: np.ndarray) -> dict[str, np.ndarray]:
        """images (B, 3, 220, 220) float32 RGB 0..255 -> {scores, class_ids, poses_3d, poses_2d}."""


class OnnxPredictor:
    """The shipped artifact: ``model.onnx`` under onnxruntime, checked against its card."""

    def __init__(self, model_dir: str | os.PathLike, threads: int = 2) -> None:
        import onnxruntime as ort

        self.card = load_model_card(model_dir)
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(Path(model_dir) / ONNX_NAME), options,
                                            providers=["CPUExecutionProvider"])
        self.name = f"onnx:{self.card['id']}"
        self.top_k = int(self.card["top_k"])

    def predict(self, images: np.ndarray) -> dict[str, np.ndarray]:
        outs = self.session.run(OUTPUT_NAMES, {"image": np.ascontiguousarray(images, np.float32)})
        return dict(zip(OUTPUT_NAMES, outs))


def answer_arrays(outs: Sequence[torch.Tensor]) -> dict[str, np.ndarray]:
    """An ``ExportGraph``'s outputs, as the ONNX session names them (``OUTPUT_NAMES``)."""
    return {name: t.cpu().numpy() for name, t in zip(OUTPUT_NAMES, outs)}


class TorchPredictor:
    """An ``ExportGraph`` run by torch (the graph before export)."""

    def __init__(self, graph: torch.nn.Module, device: str | torch.device = "cpu", name: str = "torch",
                 classes=None) -> None:
        self.graph = graph.to(device).eval()
        self.device = torch.device(device)
        self.name = name
        self.top_k = int(graph.top_k)
        self.classes = classes

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, device: str = "cpu", top_k: int = MAX_TOP_K
                        ) -> "TorchPredictor":
        from services.train.fit import load_checkpoint, graph_from_checkpoint

        ckpt = load_checkpoint(path)
        graph, classes = graph_from_checkpoint(ckpt, top_k)
        return cls(graph, device, name=f"torch:{Path(path).name}@{ckpt['step']}", classes=classes)

    @torch.no_grad()
    def predict(self, images: np.ndarray) -> dict[str, np.ndarray]:
        x = torch.as_tensor(np.asarray(images, np.float32), device=self.device)
        return answer_arrays(self.graph(x))


class MeanPosePredictor:
    """The baseline that answers the training-set mean pose for every image.

    mean_2d: (14, 2) px in the 220 box; mean_3d: (14, 3) mm.
    """

    def __init__(self, mean_2d: np.ndarray, mean_3d: np.ndarray) -> None:
        self.mean_2d = np.asarray(mean_2d, np.float32).reshape(NUM_JOINTS, 2)
        self.mean_3d = np.asarray(mean_3d, np.float32).reshape(NUM_JOINTS, 3)
        self.name = "mean-pose"
        self.top_k = 1

    def predict(self, images: np.ndarray) -> dict[str, np.ndarray]:
        b = len(images)
        return {"scores": np.ones((b, 1), np.float32), "class_ids": np.full((b, 1), -1, np.int64),
                "poses_3d": np.broadcast_to(self.mean_3d, (b, 1, NUM_JOINTS, 3)).copy(),
                "poses_2d": np.broadcast_to(self.mean_2d, (b, 1, NUM_JOINTS, 2)).copy()}


#: MediaPipe BlazePose's 33 landmarks (its ``PoseLandmark`` order) -> the COCO-17
#: keypoint of the same body point. BlazePose's "left" is the person's left, as
#: COCO's and LSP's.
BLAZEPOSE_TO_COCO: dict[str, int] = {
    "nose": 0, "l_eye": 2, "r_eye": 5, "l_ear": 7, "r_ear": 8, "l_shoulder": 11, "r_shoulder": 12,
    "l_elbow": 13, "r_elbow": 14, "l_wrist": 15, "r_wrist": 16, "l_hip": 23, "r_hip": 24,
    "l_knee": 25, "r_knee": 26, "l_ankle": 27, "r_ankle": 28,
}
BLAZEPOSE_LANDMARKS = 33
_BLAZEPOSE_COCO_INDICES = np.array([BLAZEPOSE_TO_COCO[n] for n in COCO_KEYPOINTS], dtype=np.intp)


def blazepose_to_lsp(landmarks: np.ndarray) -> np.ndarray:
    """Map BlazePose landmarks to LSP-14.

    landmarks: (..., 33, 2) px. Returns (..., 14, 2) float32 px.

    The 12 limb joints map directly; BlazePose has neither neck nor head top,
    so they are derived as for COCO annotations (``sources.coco_to_lsp``, all
    points taken as seen): neck = the shoulder midpoint S; head top =
    F + u * max(0.6 |F - S|, 0.35 |l_shoulder - r_shoulder|), F the mean of
    both eyes and both ears and u the unit vector from S to F.
    """
    lm = np.asarray(landmarks, np.float64)
    if lm.shape[-2:] != (BLAZEPOSE_LANDMARKS, 2):
        raise ShapeError("landmarks", ("...", BLAZEPOSE_LANDMARKS, 2), lm.shape)
    coco = lm[..., _BLAZEPOSE_COCO_INDICES, :]
    flags = np.full(coco.shape[:-1] + (1,), 2.0)
    return coco_to_lsp(np.concatenate([coco, flags], axis=-1))[0]


class MediaPipePredictor:
    """Off-the-shelf MediaPipe BlazePose (a 2D baseline; needs ``requirements/mediapipe.txt``).

    Runs ``mp.solutions.pose.Pose(static_image_mode=True)`` on each crop and
    maps its landmarks by ``blazepose_to_lsp``. model_complexity 1 ("full")
    by default: it is the landmark model the mediapipe wheel carries, so the
    baseline runs offline; 2 ("heavy") is fetched from storage.googleapis.com
    on first use. Where it finds no person, it answers all 14 joints at the
    crop centre (so the crop is scored, not skipped) and counts the miss in
    ``no_detection``. T = 1; poses_3d are zeros (BlazePose's world landmarks
    are not the model's camera frame, and no 3D answer is evaluated on real
    photos), scores 1, class_ids -1.
    """

    def __init__(self, model_complexity: int = 1) -> None:
        try:
            import mediapipe as mp
        except ImportError as e:
            raise InvalidInputError("the MediaPipe baseline needs the mediapipe package, which lives in its "
                                    "own venv: see scripts/mediapipe_baseline.sh") from e
        self.pose = mp.solutions.pose.Pose(static_image_mode=True, model_complexity=model_complexity)
        self.name = "mediapipe-blazepose"
        self.top_k = 1
        self.no_detection = 0

    def predict(self, images: np.ndarray) -> dict[str, np.ndarray]:
        b, _, h, w = images.shape
        poses = np.empty((b, NUM_JOINTS, 2), np.float32)
        for i, image in enumerate(images):
            rgb = np.ascontiguousarray(np.clip(image, 0, 255).round().astype(np.uint8).transpose(1, 2, 0))
            found = self.pose.process(rgb).pose_landmarks
            if found is None:
                self.no_detection += 1
                poses[i] = (w / 2, h / 2)
                continue
            poses[i] = blazepose_to_lsp(np.array([(p.x * w, p.y * h) for p in found.landmark]))
        return {"scores": np.ones((b, 1), np.float32), "class_ids": np.full((b, 1), -1, np.int64),
                "poses_3d": np.zeros((b, 1, NUM_JOINTS, 3), np.float32), "poses_2d": poses[:, None]}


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


def crop_pool_entry(pool: Pool, i: int) -> tuple[np.ndarray, np.ndarray]:
    """The 220 crop of one pool entry and its ground truth in the crop frame.

    Returns (crop (220, 220, 3) uint8 BGR, pose_2d (14, 2) px in the crop).
    Raises InvalidInputError when the entry has fewer than 2 visible joints.
    """
    image = np.ascontiguousarray(pool_image(pool, i))
    box = normalisation_box(pool.poses[i], pool.visible[i])
    return crop_to_box(image, *box), apply_affine(pool.poses[i], box_to_crop_affine(*box)).astype(np.float32)


def crop_pool_entries(pool: Pool, entries: Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The network inputs and ground truth of pool entries (``crop_pool_entry``), skipping those it refuses.

    Returns (images (N, 3, 220, 220) float32 RGB 0..255, pose_2d (N, 14, 2) px in
    the crops, visible (N, 14) bool, the number of entries skipped for too few
    visible joints); N = len(entries) - skipped.
    """
    crops, gts, vis = [], [], []
    for i in entries:
        try:
            crop, gt = crop_pool_entry(pool, i)
        except InvalidInputError:
            continue
        crops.append(crop[:, :, ::-1].transpose(2, 0, 1))
        gts.append(gt)
        vis.append(pool.visible[i])
    if not crops:
        return (np.zeros((0, 3, CROP_SIZE, CROP_SIZE), np.float32), np.zeros((0, NUM_JOINTS, 2), np.float32),
                np.zeros((0, NUM_JOINTS), bool), len(entries))
    return np.stack(crops).astype(np.float32), np.stack(gts), np.stack(vis), len(entries) - len(crops)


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


def _counting_misses(predictor: Predictor, evaluate: Callable[[], dict]) -> dict:
    """The summary ``evaluate()`` returns, plus "no_detection" (the misses during
    this call) for a predictor that counts them."""
    before = getattr(predictor, "no_detection", None)
    summary = evaluate()
    if before is not None:
        summary["no_detection"] = predictor.no_detection - before
    return summary


def run_eval(model_dir: Path | None = None, checkpoint: Path | None = None, baseline: bool = False,
             shards: Sequence[Path] = (), split: str = "val", val_fraction: float = 0.05,
             lsp: Path | None = None, include_ids: Path | None = None, out: Path | None = None,
             batch_size: int = 32, k: int | None = None, device: str = "auto", mediapipe: bool = False,
             baseline_shards: Sequence[Path] = (), exclude_ids: Path | None = None) -> dict:
    """The ``eval`` command: every requested predictor on every requested data set.

    Predictors: the ONNX model in ``model_dir``, the torch ``checkpoint``,
    with ``baseline`` the mean pose of the checkpoint's training split (or,
    when no checkpoint is given, of the train split of ``baseline_shards``,
    else the one in ``model_dir``'s weights.pt, else of ``shards``), and with
    ``mediapipe`` MediaPipe BlazePose (``MediaPipePredictor``; its summaries
    add "no_detection", the crops where it found no person). Data: the
    ``split`` of ``shards`` and the LSP-format folder ``lsp`` (restricted to
    the ids of the ``include_ids`` JSON file when given, without those of
    ``exclude_ids``: e.g. every photo but the held-out ones). Returns
    {"results": {"{data}/{predictor}": summary}, "table": str}; writes it to
    ``out`` as JSON when given.
    """
    from services.train.fit import load_checkpoint, resolve_device
    from shared.shards import write_json_atomic

    predictors: list[Predictor] = []
    if model_dir is not None:
        predictors.append(OnnxPredictor(model_dir))
    if checkpoint is not None:
        predictors.append(TorchPredictor.from_checkpoint(checkpoint, device=str(resolve_device(device))))
    if baseline:
        source = baseline_shards or shards  # without a checkpoint, the shards that give the mean pose
        mean_from = checkpoint
        if mean_from is None and not baseline_shards and model_dir is not None:
            mean_from = Path(model_dir) / WEIGHTS_NAME if (Path(model_dir) / WEIGHTS_NAME).is_file() else None
        if mean_from is not None:
            mean = load_checkpoint(mean_from)["mean_pose"]
            predictors.append(MeanPosePredictor(np.asarray(mean["pose_2d"]), np.asarray(mean["pose_3d"])))
        elif source:
            from services.train.data import read_labels, resolve_shards

            labels = read_labels(resolve_shards(source), "train", val_fraction)
            if not len(labels.ids):
                raise DataSourceError(str(source[0]), "no training sample for the mean-pose baseline")
            predictors.append(MeanPosePredictor(labels.poses_2d.mean(0), labels.poses_3d.mean(0)))
        else:
            raise InvalidInputError("the mean-pose baseline needs a checkpoint or training shards")
    if mediapipe:
        predictors.append(MediaPipePredictor())
    if not predictors:
        raise InvalidInputError("nothing to evaluate: give a model directory, a checkpoint or a baseline")
    if not shards and lsp is None:
        raise InvalidInputError("no data to evaluate on: give shard directories and/or an LSP folder")
    if exclude_ids is not None and lsp is None:
        raise InvalidInputError("exclude_ids leaves photos out of an LSP folder: give one", field="exclude_ids")
    ids = read_id_list(include_ids) if include_ids is not None else None
    results: dict[str, dict] = {}
    if shards:
        from services.train.data import resolve_shards

        found = resolve_shards(shards)
        for p in predictors:
            results[f"shards:{split}/{p.name}"] = _counting_misses(
                p, lambda: evaluate_shards(p, found, split, val_fraction, batch_size, ids, k))
    if lsp is not None:
        from shared.sources import load_pool

        pool = load_pool([("lsp", Path(lsp))], mirror=False,
                         exclude_ids=read_id_list(exclude_ids) if exclude_ids is not None else None)
        for p in predictors:
            summary = _counting_misses(p, lambda: evaluate_pool(p, pool, ids, batch_size, k))
            summary["pool_stats"] = dict(pool.stats)  # what the loader's annotation filters dropped
            results[f"lsp:{Path(lsp).name}/{p.name}"] = summary
    report = {"results": results, "table": format_table(results)}
    if out is not None:
        write_json_atomic(out, report)
    return report

