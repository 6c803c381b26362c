"""The training loop: pose classes, model, optimiser, checkpoints and resume.

``fit(settings)`` trains one run in ``settings.run_dir``:

1. reads the training-split labels and fits the K pose classes
   (``services.train.classes``; class heads only) and the mean pose (baseline);
2. trains with AdamW, a linear warm-up and a cosine decay over
   ``decay_steps`` (independent of ``max_steps``, so that stopping early and
   resuming does not change the schedule);
3. logs to ``metrics.jsonl`` every ``log_every`` steps and validates every
   ``eval_every`` steps (and at the end) on the validation split;
4. writes ``checkpoint.pt`` every ``checkpoint_every`` steps and at the end;
   on SIGTERM it finishes the step, writes it and stops (``FitResult.stopped``;
   a second SIGTERM ends the process at once).

Resume (``resume=True``) restores the model, optimiser, scheduler, step,
epoch, the position in the epoch (the batches already seen are skipped
without decoding), and the torch/numpy/python RNG states, so that a run cut
at step N and resumed gives the weights the uninterrupted run has (exactly on
CPU with ``num_workers`` unchanged). The resumed run keeps the checkpoint's
settings; only the fields given as overrides change, and the ones that
define the data or the model may not.

Runs on CUDA when present (``device="auto"``), and under ``torchrun`` with
DDP (rank 0 logs and checkpoints; each rank reads its own shards). With
``precision`` bf16 (or auto on a device with native bfloat16) the forward
pass runs under autocast (mixed precision); the log records which.
"""

from __future__ import annotations

import json
import math
import os
import random
import shlex
import signal
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from shared.camera import CROP_SIZE, roll_view
from shared.clustering import PoseClasses
from shared.errors import DataSourceError, InvalidInputError
from shared.modelcard import MAX_TOP_K
from shared.shards import sha256_file, write_text_atomic
from services.train.classes import fit_pose_classes, save_classes
from services.train.config import POSE_2D_WEIGHT, Settings
from services.train.data import (Augment, LabelSet, ShardStream, draw_rolls, make_loader, read_labels,
                                 resolve_shards)
from services.train.evaluate import Evaluation, answer_arrays
from services.train.models import (APPENDABLE, CLASS_HEADS, GROWABLE, ExportGraph, PoseNet, build_model,
                                   cell_centres, encode_regression_targets, join_heads, split_hybrid)

CHECKPOINT_NAME = "checkpoint.pt"
METRICS_NAME = "metrics.jsonl"
CHECKPOINT_FORMAT = 1
#: Settings a resumed run may not change: they define the data, the classes or the model.
LOCKED_ON_RESUME = ("shards", "arch", "head", "num_classes", *GROWABLE, "seed", "batch_size", "val_fraction",
                    "roll_prob", "tilt_deg", "init_from")
DECAY_FLOOR = 0.01  # the cosine decays to this fraction of lr, then stays


@dataclass
class FitResult:
    run_dir: Path
    checkpoint: Path
    start_step: int
    step: int
    num_classes: int
    last_log: dict
    val: dict
    stopped: bool = False  # by SIGTERM, before max_steps: the checkpoint is at ``step``

    def to_dict(self) -> dict:
        return {"run_dir": str(self.run_dir), "checkpoint": str(self.checkpoint), "start_step": self.start_step,
                "step": self.step, "num_classes": self.num_classes, "last_log": self.last_log, "val": self.val,
                "stopped": self.stopped}


@contextmanager
def stop_requests(signum: int = signal.SIGTERM):
    """A list that receives ``signum`` when it arrives, in place of its default action (ending the process).

    The first one only asks (the caller checks the list between steps); a second one acts as it would
    without this. Off the main thread, where Python cannot catch signals, the list stays empty.
    """
    got: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield got
        return

    def ask(num: int, _frame) -> None:
        got.append(num)
        signal.signal(num, signal.SIG_DFL)

    previous = signal.signal(signum, ask)
    try:
        yield got
    finally:
        signal.signal(signum, previous)


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when available, else CPU; anything else as torch reads it."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise InvalidInputError(f"device {name!r} requested but CUDA is not available")
    return device


def resolve_precision(name: str, device: torch.device) -> torch.dtype | None:
    """``Settings.precision`` on ``device`` -> the autocast dtype (torch.bfloat16), or None for float32."""
    if name == "fp32":
        return None
    if name == "bf16":
        return torch.bfloat16
    if device.type == "cuda":
        native = torch.cuda.is_bf16_supported()
    else:  # torch's own probes of the CPU (private: a torch without them reads as no support)
        native = any(getattr(torch.cpu, probe, lambda: False)()
                     for probe in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"))
    return torch.bfloat16 if native else None


def lr_factor(step: int, warmup_steps: int, decay_steps: int) -> float:
    """Multiplier of the base learning rate at a step: linear warm-up, then cosine to DECAY_FLOOR."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    t = min(1.0, (step - warmup_steps) / max(1, decay_steps - warmup_steps))
    return DECAY_FLOOR + (1 - DECAY_FLOOR) * 0.5 * (1 + math.cos(math.pi * t))


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def rng_state() -> dict:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def describe_manifests(shard_paths: list[Path]) -> list[dict]:
    """{"path", "sha256"} of the manifest.json of each shard folder trained on (sha256 None when absent).

    A single ``.tar`` shard stands for its folder's manifest; each folder is listed once.
    """
    folders = dict.fromkeys(Path(p).parent if Path(p).is_file() else Path(p) for p in shard_paths)
    out = []
    for folder in folders:
        manifest = folder / "manifest.json"
        out.append({"path": str(manifest), "sha256": sha256_file(manifest) if manifest.is_file() else None})
    return out


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read a checkpoint written by ``fit``; DataSourceError when missing or not one."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    if not path.is_file():
        raise DataSourceError(str(path), "no checkpoint here")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # torch.load raises many types for a corrupt file
        raise DataSourceError(str(path), f"unreadable checkpoint: {e}") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise DataSourceError(str(path), "not a checkpoint of this trainer (format mismatch)")
    return ckpt


def classes_from_checkpoint(ckpt: dict) -> PoseClasses | None:
    c = ckpt.get("classes")
    if c is None:
        return None
    return PoseClasses(np.asarray(c["means_3d"]), np.asarray(c["means_2d"]), np.asarray(c["counts"]))


def checkpoint_parts(ckpt: dict) -> dict[str, int]:
    """A checkpoint's size of each growable part (0: one written before the part existed)."""
    return {field: ckpt.get(field, 0) for field in GROWABLE}


def model_from_checkpoint(ckpt: dict) -> PoseNet:
    net = build_model(ckpt["arch"], ckpt["head"], ckpt["num_classes"], **checkpoint_parts(ckpt))
    net.load_state_dict(ckpt["model"])
    return net.eval()


def graph_from_checkpoint(ckpt: dict, top_k: int = MAX_TOP_K, refine: bool = True, flip: bool = False,
                          zoom: float = 1.0) -> tuple[ExportGraph, PoseClasses | None]:
    """The servable graph of a checkpoint (and its classes); ``refine``, ``flip``, ``zoom``: see ExportGraph."""
    classes = classes_from_checkpoint(ckpt)
    net = model_from_checkpoint(ckpt)
    if classes is None:
        return ExportGraph(net, flip=flip, zoom=zoom).eval(), None
    graph = ExportGraph(net, torch.from_numpy(classes.means_3d), torch.from_numpy(classes.means_2d), top_k, refine,
                        flip, zoom)
    return graph.eval(), classes


#: What a checkpoint keeps only to resume its own run (``weights_only`` drops them).
RESUME_STATE = ("optimizer", "scheduler", "rng")


def weights_only(ckpt: dict) -> dict:
    """A checkpoint without its resume state: the weights, classes, mean pose, settings and history.

    A start for fine-tuning (``Settings.init_from``) and for export; it cannot be resumed.
    """
    return {k: v for k, v in ckpt.items() if k not in RESUME_STATE}


def log_until(path: Path, step: int) -> str:
    """The whole records of a run's log (``metrics.jsonl``) up to ``step``: a run killed after its last
    checkpoint has logged steps its resumption logs again, and may have left a cut last line."""
    return "".join(line for line in path.read_text().splitlines(keepends=True)
                   if line.endswith("\n") and json.loads(line)["step"] <= step)


def save_atomic(obj: dict, path: Path) -> None:
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def resume_settings(run_dir: str | os.PathLike, overrides: dict | None = None) -> Settings:
    """The settings of the run in ``run_dir`` with ``overrides`` applied.

    Raises InvalidInputError when an override changes a field of
    LOCKED_ON_RESUME, DataSourceError when there is no checkpoint.
    """
    saved = load_checkpoint(Path(run_dir) / CHECKPOINT_NAME)["settings"]
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    changed = [k for k in settings_changes(saved, overrides) if k in LOCKED_ON_RESUME]
    if changed:
        raise InvalidInputError(f"a resumed run cannot change {changed}; start a new run directory instead",
                                fields=changed)
    return Settings(**{**saved, **overrides, "run_dir": Path(run_dir)})


def settings_changes(saved: dict, overrides: dict) -> dict[str, tuple]:
    """{field: (saved value, new value)} for each field that ``overrides`` (Settings fields) would change in
    a checkpoint's ``saved`` settings, both as JSON values (paths as strings; fields a run older than a
    field lacks read as its default)."""
    before = Settings(**saved).model_dump(mode="json")
    after = Settings(**{**saved, **overrides}).model_dump(mode="json")
    return {k: (before[k], after[k]) for k in overrides if before[k] != after[k]}


def load_init(settings: Settings) -> dict:
    """The checkpoint a fine-tuning run starts from; it must match the run's arch and head.

    The run takes its weights, classes (so K too) and mean pose; optimiser,
    schedule and step start afresh. Each of its grown parts (``GROWABLE``:
    context path, backbone blocks, global context) is the run's, or none: a run may add one to
    a network without (``init_weights``), not reshape one; the backbone blocks
    may also be fewer than the run's (``APPENDABLE``: the run appends the rest).
    """
    init = load_checkpoint(settings.init_from)
    for field in ("arch", "head"):
        if init[field] != getattr(settings, field):
            raise InvalidInputError(f"--init-from is a {init[field]!r} {field} but this run asks for "
                                    f"{getattr(settings, field)!r}", field=field)
    for field, have in checkpoint_parts(init).items():
        want = getattr(settings, field)
        if have not in (0, want) and not (field in APPENDABLE and have < want):
            raise InvalidInputError(f"--init-from has {field} {have} but this run asks for {want}", field=field)
    return init


def grown_parts(settings: Settings) -> dict[str, int]:
    """The run's size of each growable part (``GROWABLE``), as build_model and checkpoints take them."""
    return {field: getattr(settings, field) for field in GROWABLE}


def init_weights(net: PoseNet, state: dict) -> None:
    """Load an ``init_from`` state into ``net``; a grown part the state lacks keeps its identity start."""
    missing, unexpected = net.load_state_dict(state, strict=False)
    grown = [k for k in missing if not k.startswith(tuple(GROWABLE.values()))]
    if grown or unexpected:
        raise RuntimeError(f"init_from weights do not fit: missing {grown}, unexpected {unexpected}")


def _setup_distributed(device: torch.device) -> tuple[int, int, torch.device]:
    """Join the torchrun process group when WORLD_SIZE > 1; returns (rank, world, device)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, device
    if not torch.distributed.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        torch.distributed.init_process_group(backend)
    if device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    return torch.distributed.get_rank(), world, device


def augment_of(settings: Settings) -> Augment:
    return Augment(settings.flip_prob, settings.colour_jitter, settings.scale_jitter, settings.roll_prob,
                   settings.tilt_deg, settings.shift_jitter, settings.erase_prob)


def rolled_labels(labels: LabelSet, aug: Augment, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The (poses_3d, poses_2d) of the labels, each rolled as the augmentation would (one draw each).

    The classes must tile the space of the poses that training shows, so with
    camera roll on they are fitted on rolled poses.
    """
    if aug.roll_prob <= 0 and aug.tilt_deg <= 0:
        return labels.poses_3d, labels.poses_2d
    angles = draw_rolls(aug, np.random.default_rng([seed, 3]), len(labels.ids))
    p3, p2 = labels.poses_3d.copy(), labels.poses_2d.copy()
    for i in np.flatnonzero(angles):
        p2[i], p3[i], _ = roll_view(labels.poses_2d[i], labels.poses_3d[i], float(angles[i]))
    return p3, p2


def _fit_classes(settings: Settings, shards: list[Path], rank: int, world: int) -> tuple[dict | None, dict, dict]:
    """Fit the classes (rank 0) and share them; returns (classes dict, mean pose, label errors)."""
    payload = [None]
    if rank == 0:
        errors: dict[str, int] = {}
        labels = read_labels(shards, "train", settings.val_fraction, errors)
        if not labels.ids:
            raise DataSourceError(str(settings.shards[0]), f"no usable training sample (skipped: {errors})")
        mean = {"pose_2d": labels.poses_2d.mean(0), "pose_3d": labels.poses_3d.mean(0)}
        classes = None
        if settings.head in CLASS_HEADS:
            poses_3d, poses_2d = rolled_labels(labels, augment_of(settings), settings.seed)
            pc = fit_pose_classes(poses_3d, poses_2d, settings.num_classes, settings.seed,
                                  settings.kmeans_batch_size)
            classes = {"means_3d": pc.means_3d, "means_2d": pc.means_2d, "counts": pc.counts}
        payload = [(classes, mean, errors)]
    if world > 1:
        torch.distributed.broadcast_object_list(payload, src=0)
    return payload[0]


def joint_l1(pred: torch.Tensor, target: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
    """Mean over the visible joints of |du| + |dv| in units of the 220 box side.

    pred, target: (B, 14, 2) px; visible: (B, 14) bool. Returns a scalar.
    """
    weight = visible.to(pred.dtype)
    per_joint = (pred - target).abs().sum(dim=-1) / CROP_SIZE
    return (per_joint * weight).sum() / weight.sum().clamp(min=1.0)


#: The spread of ``heatmap_ce``'s target about an annotated joint, in cells of the 2D branch's grid.
HEATMAP_SIGMA_CELLS = 1.0


def heatmap_ce(heatmaps: torch.Tensor, target: torch.Tensor, visible: torch.Tensor,
               sigma_cells: float = HEATMAP_SIGMA_CELLS, size: float = CROP_SIZE) -> torch.Tensor:
    """Mean over the visible joints inside the box of the cross-entropy of each heatmap's softmax over
    its cells against a Gaussian of ``sigma_cells`` about the joint (normalised over the cells).

    heatmaps: (B, 14, h, w) scores over cells tiling a ``size`` px square (``models.soft_argmax``);
    target: (B, 14, 2) px; visible: (B, 14) bool. Returns a scalar, nats (a uniform heatmap scores
    log(h w); no heatmap scores below the target's own entropy).
    """
    b, j, h, w = heatmaps.shape
    log_p = torch.log_softmax(heatmaps.float().reshape(b, j, h * w), dim=-1)
    target = target.float()
    du = (cell_centres(w, size, target) - target[..., 0, None]) / (size / w)  # (B, 14, w) cells
    dv = (cell_centres(h, size, target) - target[..., 1, None]) / (size / h)  # (B, 14, h)
    d2 = du[..., None, :] ** 2 + dv[..., :, None] ** 2  # (B, 14, h, w)
    q = torch.softmax(-d2.reshape(b, j, h * w) / (2.0 * sigma_cells ** 2), dim=-1)
    inside = visible & (target >= 0).all(dim=-1) & (target < size).all(dim=-1)
    weight = inside.to(log_p.dtype)
    return (-(q * log_p).sum(dim=-1) * weight).sum() / weight.sum().clamp(min=1.0)


def batch_loss(net: nn.Module, head: str, batch: dict, device: torch.device,
               pose_2d_weight: float = POSE_2D_WEIGHT, out: torch.Tensor | None = None,
               autocast: torch.dtype | None = None, heatmap_weight: float = 0.0,
               heatmaps: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
    """The loss of one stream batch: cross-entropy over the K classes (plus, for the hybrid
    head, ``pose_2d_weight`` times the 2D branch's ``joint_l1`` and ``heatmap_weight`` times its
    ``heatmap_ce``), or the MSE of the normalised 70-D regression target. ``out`` (and for the
    heatmap term ``heatmaps``): the net's output for the batch, when already run (``heatmaps=True``
    and ``join_heads``); ``autocast``: run the net under autocast to this dtype
    (``resolve_precision``); the loss is computed in float32 either way.
    Returns (loss, {"accuracy"} for the class heads, and "joint_l1", and "heatmap_ce")."""
    with_heatmaps = head == "hybrid" and heatmap_weight > 0
    if out is None:
        with torch.autocast(device.type, dtype=autocast or torch.bfloat16, enabled=autocast is not None):
            images = batch["image"].to(device, non_blocking=True).float()
            if with_heatmaps:
                layer, heatmaps = net(images, heatmaps=True)
                out = join_heads(layer, heatmaps)
            else:
                out = net(images)
    out = out.float()
    if head in CLASS_HEADS:
        logits, pose_2d = split_hybrid(out) if head == "hybrid" else (out, None)
        target = batch["label"].to(device)
        # Soft targets where the stream gives them (lifted photos), else the one class.
        loss = nn.functional.cross_entropy(logits, batch["target"].to(device) if "target" in batch else target)
        extra = {"accuracy": float((logits.argmax(1) == target).float().mean())}
        if pose_2d is not None:
            l1 = joint_l1(pose_2d, batch["pose_2d"].to(device), batch["visible"].to(device))
            loss = loss + pose_2d_weight * l1
            extra["joint_l1"] = float(l1.detach())
        if with_heatmaps:
            if heatmaps is None:
                raise ValueError("the heatmap loss needs the 2D branch's heatmaps beside the output")
            ce = heatmap_ce(heatmaps, batch["pose_2d"].to(device), batch["visible"].to(device))
            loss = loss + heatmap_weight * ce
            extra["heatmap_ce"] = float(ce.detach())
        return loss, extra
    target = encode_regression_targets(batch["pose_3d"].to(device), batch["pose_2d"].to(device))
    return nn.functional.mse_loss(out, target), {}


@torch.no_grad()
def validate(net: PoseNet, classes: PoseClasses | None, loader, device: torch.device, max_batches: int,
             top_k: int = MAX_TOP_K, pose_2d_weight: float = POSE_2D_WEIGHT, heatmap_weight: float = 0.0) -> dict:
    """Loss and pose metrics (``evaluate.Evaluation``) on at most ``max_batches`` validation batches."""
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


def fit(settings: Settings, resume: bool = False, command: str | None = None) -> FitResult:
    """Train (or resume) the run in ``settings.run_dir``; see the module docstring."""
    device = resolve_device(settings.device)
    rank, world, device = _setup_distributed(device)
    autocast = resolve_precision(settings.precision, device)
    run_dir = Path(settings.run_dir)
    ckpt_path = run_dir / CHECKPOINT_NAME
    shards = resolve_shards(settings.shards)
    if ckpt_path.exists() and not resume:
        raise InvalidInputError(f"{ckpt_path} exists: pass --resume to continue it, or choose a new run directory")
    command = command or shlex.join([os.path.basename(sys.executable), *sys.argv])
    seed_everything(settings.seed)

    init = None
    if resume:
        ckpt = load_checkpoint(ckpt_path)
        classes_d, mean_pose, label_errors = ckpt["classes"], ckpt["mean_pose"], ckpt.get("label_errors", {})
        num_classes = ckpt["num_classes"]
    elif settings.init_from is not None:
        ckpt, init = None, load_init(settings)
        classes_d, mean_pose, label_errors = init["classes"], init["mean_pose"], {}
        num_classes = init["num_classes"]
    else:
        ckpt = None
        classes_d, mean_pose, label_errors = _fit_classes(settings, shards, rank, world)
        num_classes = len(classes_d["counts"]) if classes_d is not None else settings.num_classes
    classes = PoseClasses(np.asarray(classes_d["means_3d"]), np.asarray(classes_d["means_2d"]),
                          np.asarray(classes_d["counts"])) if classes_d is not None else None

    net = build_model(settings.arch, settings.head, num_classes, **grown_parts(settings)).to(device)
    optimiser = torch.optim.AdamW(net.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda s: lr_factor(s, settings.warmup_steps, settings.decay_steps))
    step, epoch, batch_in_epoch = 0, 0, 0
    if ckpt is not None:
        net.load_state_dict(ckpt["model"])
        optimiser.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        step, epoch, batch_in_epoch = ckpt["step"], ckpt["epoch"], ckpt["batch_in_epoch"]
        set_rng_state(ckpt["rng"])
    elif init is not None:
        init_weights(net, init["model"])
    start_step = step
    # The first command made the run; resumes are appended.
    commands = [*ckpt["commands"], command] if ckpt is not None else [command]
    model = nn.parallel.DistributedDataParallel(net) if world > 1 else net

    augment = augment_of(settings)
    train_stream = ShardStream(shards, "train", settings.val_fraction, classes, augment,
                               settings.shuffle_buffer, settings.seed, soft_label_px=settings.soft_label_px)
    val_stream = ShardStream(shards, "val", settings.val_fraction, classes, rank=0, world_size=1)  # rank 0: all of it
    val_loader = make_loader(val_stream, settings.batch_size, 0, drop_last=False)

    is_main = rank == 0
    if is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        if classes is not None and not resume:
            save_classes(run_dir / "classes.npz", classes)
    manifests = describe_manifests(settings.shards)
    init_from = ckpt.get("init_from") if ckpt is not None else (
        {"path": str(settings.init_from), "step": init["step"], "commands": init["commands"]} if init else None)
    log_path = run_dir / METRICS_NAME
    if is_main and resume and log_path.exists():  # what a killed run logged after its checkpoint is redone
        write_text_atomic(log_path, log_until(log_path, step))
    last_log: dict = {}
    val: dict = ckpt.get("val", {}) if ckpt is not None else {}

    def log(record: dict) -> None:
        if is_main:
            with open(log_path, "a") as f:
                f.write(json.dumps(record) + "\n")

    def save() -> None:
        if not is_main:
            return
        save_atomic({
            "format": CHECKPOINT_FORMAT, "step": step, "epoch": epoch, "batch_in_epoch": batch_in_epoch,
            "arch": settings.arch, "head": settings.head, "num_classes": num_classes,
            **grown_parts(settings), "model": net.state_dict(),
            "optimizer": optimiser.state_dict(), "scheduler": scheduler.state_dict(),
            "rng": rng_state(), "settings": settings.model_dump(mode="json"),
            "classes": classes_d, "mean_pose": mean_pose, "label_errors": label_errors,
            "manifests": manifests, "commands": commands, "seed": settings.seed, "val": val,
            "data_errors": train_stream.error_counts(), "init_from": init_from,
        }, ckpt_path)

    validated_at = None  # the step this process last validated

    def run_validation() -> None:
        nonlocal val, validated_at
        if is_main:
            val = validate(net, classes, val_loader, device, settings.val_batches,
                           pose_2d_weight=settings.pose_2d_weight, heatmap_weight=settings.heatmap_weight)
            log({"step": step, "val": val})
        validated_at = step

    net.train()
    with stop_requests() as stop:  # SIGTERM: checkpoint after this step and return
        bar = tqdm(total=settings.max_steps, initial=step, desc="fit", unit="step", disable=not is_main,
                   dynamic_ncols=True)
        window_start, window_images = time.perf_counter(), 0
        while step < settings.max_steps and not stop:
            train_stream.set_epoch(epoch, batch_in_epoch, settings.batch_size)
            loader = make_loader(train_stream, settings.batch_size, settings.num_workers, drop_last=True,
                                 generator=torch.Generator().manual_seed(settings.seed * 1000003 + epoch))
            batches_this_pass = 0
            for batch in loader:
                loss, extra = batch_loss(model, settings.head, batch, device, settings.pose_2d_weight,
                                         autocast=autocast, heatmap_weight=settings.heatmap_weight)
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                optimiser.step()
                scheduler.step()
                step += 1
                batch_in_epoch += 1
                batches_this_pass += 1
                window_images += len(batch["image"])
                bar.update(1)
                bar.set_postfix(loss=f"{loss.item():.4f}", epoch=epoch)
                if step % settings.log_every == 0 or step == settings.max_steps:
                    now = time.perf_counter()
                    last_log = {"step": step, "epoch": epoch, "loss": loss.item(), **extra,
                                "lr": scheduler.get_last_lr()[0], "precision": "bf16" if autocast else "fp32",
                                "images_per_s": window_images / max(now - window_start, 1e-9),
                                "skipped": train_stream.error_counts()}
                    log(last_log)
                    window_start, window_images = now, 0
                if step % settings.eval_every == 0:
                    run_validation()
                if step % settings.checkpoint_every == 0:
                    save()
                if step >= settings.max_steps or stop:
                    break
            else:
                if batches_this_pass == 0 and batch_in_epoch == 0:
                    raise DataSourceError(str(settings.shards[0]), "an epoch gave no full training batch "
                                          f"(batch_size {settings.batch_size}; skipped: {train_stream.error_counts()})")
                epoch, batch_in_epoch = epoch + 1, 0
    bar.close()
    stopped = bool(stop) and step < settings.max_steps
    if not stopped and (step > start_step or not val) and validated_at != step:  # once per step
        run_validation()
    save()
    if world > 1:
        torch.distributed.barrier()
    return FitResult(run_dir, ckpt_path, start_step, step, num_classes, last_log, val, stopped)
