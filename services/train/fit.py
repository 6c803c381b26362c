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

The loop reads in named stages: ``start_run`` (device, start point, network,
optimiser, restored state), ``make_stages`` (the streams), ``train_until_done``
over ``train_pass`` and ``train_step``, ``log_step``, ``run_validation`` and
``save_run``. Checkpoints are ``services.train.checkpoint``, the losses
``services.train.losses``, the validation ``services.train.evaluation``.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from services.common.cli import progress_bar
from services.train.augment import Augment, draw_rolls
from services.train.checkpoint import (CHECKPOINT_FORMAT, CHECKPOINT_NAME, describe_manifests, grown_parts,
                                       init_weights, load_checkpoint, load_init, log_until, save_atomic)
from services.train.classes import fit_pose_classes, save_classes
from services.train.config import Settings
from services.train.data import ShardStream, make_loader, resolve_shards
from services.train.evaluation import validate
from services.train.labels import LabelSet, read_labels
from services.train.losses import batch_loss
from services.train.models import CLASS_HEADS, PoseNet, build_model
from services.train.runtime import (resolve_device, resolve_precision, rng_state, seed_everything, set_rng_state,
                                    setup_distributed, stop_requests)
from shared.camera import roll_view
from shared.clustering import PoseClasses
from shared.errors import DataSourceError, InvalidInputError
from shared.shards import write_text_atomic

# recipes/default imports these from here; their home is ``services.train.checkpoint``.
from services.train.checkpoint import checkpoint_parts, settings_changes, weights_only  # noqa: E402,F401

METRICS_NAME = "metrics.jsonl"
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


def lr_factor(step: int, warmup_steps: int, decay_steps: int) -> float:
    """Multiplier of the base learning rate at a step: linear warm-up, then cosine to DECAY_FLOOR."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    t = min(1.0, (step - warmup_steps) / max(1, decay_steps - warmup_steps))
    return DECAY_FLOOR + (1 - DECAY_FLOOR) * 0.5 * (1 + math.cos(math.pi * t))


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


@dataclass
class Run:
    """One training run while it trains: the network, its optimiser, where it is, what it logs and saves."""

    settings: Settings
    net: PoseNet
    model: nn.Module  # the net, or the net under DistributedDataParallel
    optimiser: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    classes_d: dict | None  # the classes as a checkpoint stores them (None for a regressor)
    classes: PoseClasses | None
    mean_pose: dict
    label_errors: dict
    num_classes: int
    commands: list[str]
    init_from: dict | None
    shards: list[Path]  # the shard files trained on
    device: torch.device
    autocast: torch.dtype | None
    rank: int
    world: int
    step: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0
    start_step: int = 0
    val: dict = field(default_factory=dict)
    last_log: dict = field(default_factory=dict)
    validated_at: int | None = None  # the step this process last validated

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def run_dir(self) -> Path:
        return Path(self.settings.run_dir)

    def log(self, record: dict) -> None:
        """Append a record to ``metrics.jsonl`` (rank 0 only)."""
        if self.is_main:
            with open(self.run_dir / METRICS_NAME, "a") as f:
                f.write(json.dumps(record) + "\n")


def starting_point(settings: Settings, shards: list[Path], resume: bool, rank: int, world: int
                   ) -> tuple[dict | None, dict | None, dict]:
    """Where a run starts: (its checkpoint when resumed, the ``init_from`` checkpoint when fine-tuning,
    {"classes", "mean_pose", "label_errors", "num_classes"}); a new run fits its classes here."""
    if resume:
        ckpt = load_checkpoint(Path(settings.run_dir) / CHECKPOINT_NAME)
        return ckpt, None, {"classes": ckpt["classes"], "mean_pose": ckpt["mean_pose"],
                            "label_errors": ckpt.get("label_errors", {}), "num_classes": ckpt["num_classes"]}
    if settings.init_from is not None:
        init = load_init(settings)
        return None, init, {"classes": init["classes"], "mean_pose": init["mean_pose"], "label_errors": {},
                            "num_classes": init["num_classes"]}
    classes_d, mean_pose, label_errors = _fit_classes(settings, shards, rank, world)
    num_classes = len(classes_d["counts"]) if classes_d is not None else settings.num_classes
    return None, None, {"classes": classes_d, "mean_pose": mean_pose, "label_errors": label_errors,
                        "num_classes": num_classes}


def start_run(settings: Settings, resume: bool, command: str) -> Run:
    """Set up the device, the start point, the network, optimiser and schedule, restored when resumed."""
    rank, world, device = setup_distributed(resolve_device(settings.device))
    autocast = resolve_precision(settings.precision, device)
    ckpt_path = Path(settings.run_dir) / CHECKPOINT_NAME
    shards = resolve_shards(settings.shards)
    if ckpt_path.exists() and not resume:
        raise InvalidInputError(f"{ckpt_path} exists: pass --resume to continue it, or choose a new run directory")
    seed_everything(settings.seed)
    ckpt, init, start = starting_point(settings, shards, resume, rank, world)
    classes_d = start["classes"]
    classes = PoseClasses(np.asarray(classes_d["means_3d"]), np.asarray(classes_d["means_2d"]),
                          np.asarray(classes_d["counts"])) if classes_d is not None else None
    net = build_model(settings.arch, settings.head, start["num_classes"], **grown_parts(settings)).to(device)
    optimiser = torch.optim.AdamW(net.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda s: lr_factor(s, settings.warmup_steps, settings.decay_steps))
    run = Run(settings, net, net, optimiser, scheduler, classes_d, classes, start["mean_pose"],
              start["label_errors"], start["num_classes"], [command], None, shards, device, autocast, rank, world)
    if ckpt is not None:
        restore(run, ckpt)
    elif init is not None:
        init_weights(net, init["model"])
        run.init_from = {"path": str(settings.init_from), "step": init["step"], "commands": init["commands"]}
    run.model = nn.parallel.DistributedDataParallel(net) if world > 1 else net
    return run


def restore(run: Run, ckpt: dict) -> None:
    """Put a resumed run where its checkpoint left it; the first command made the run, resumes are appended."""
    run.net.load_state_dict(ckpt["model"])
    run.optimiser.load_state_dict(ckpt["optimizer"])
    run.scheduler.load_state_dict(ckpt["scheduler"])
    run.step, run.epoch, run.batch_in_epoch = ckpt["step"], ckpt["epoch"], ckpt["batch_in_epoch"]
    run.start_step = run.step
    set_rng_state(ckpt["rng"])
    run.commands = [*ckpt["commands"], *run.commands]
    run.init_from = ckpt.get("init_from")
    run.val = ckpt.get("val", {})


def prepare_run_dir(run: Run, resume: bool) -> None:
    """Create the run folder, write the classes of a new run, cut a resumed run's log back to its checkpoint."""
    if not run.is_main:
        return
    run.run_dir.mkdir(parents=True, exist_ok=True)
    if run.classes is not None and not resume:
        save_classes(run.run_dir / "classes.npz", run.classes)
    log_path = run.run_dir / METRICS_NAME
    if resume and log_path.exists():  # what a killed run logged after its checkpoint is redone
        write_text_atomic(log_path, log_until(log_path, run.step))


def save_run(run: Run, train_stream: ShardStream, manifests: list[dict]) -> None:
    """Write ``checkpoint.pt`` (rank 0 only), atomically."""
    if not run.is_main:
        return
    s = run.settings
    save_atomic({
        "format": CHECKPOINT_FORMAT, "step": run.step, "epoch": run.epoch, "batch_in_epoch": run.batch_in_epoch,
        "arch": s.arch, "head": s.head, "num_classes": run.num_classes,
        **grown_parts(s), "model": run.net.state_dict(),
        "optimizer": run.optimiser.state_dict(), "scheduler": run.scheduler.state_dict(),
        "rng": rng_state(), "settings": s.model_dump(mode="json"),
        "classes": run.classes_d, "mean_pose": run.mean_pose, "label_errors": run.label_errors,
        "manifests": manifests, "commands": run.commands, "seed": s.seed, "val": run.val,
        "data_errors": train_stream.error_counts(), "init_from": run.init_from,
    }, run.run_dir / CHECKPOINT_NAME)


def run_validation(run: Run, val_loader) -> None:
    """Validate (rank 0) and log it; every rank notes the step."""
    if run.is_main:
        s = run.settings
        run.val = validate(run.net, run.classes, val_loader, run.device, s.val_batches,
                           pose_2d_weight=s.pose_2d_weight, heatmap_weight=s.heatmap_weight)
        run.log({"step": run.step, "val": run.val})
    run.validated_at = run.step


def train_step(run: Run, batch: dict) -> tuple[torch.Tensor, dict]:
    """One optimiser step on one batch; returns (the loss, its extra metrics)."""
    s = run.settings
    loss, extra = batch_loss(run.model, s.head, batch, run.device, s.pose_2d_weight,
                             autocast=run.autocast, heatmap_weight=s.heatmap_weight)
    run.optimiser.zero_grad(set_to_none=True)
    loss.backward()
    run.optimiser.step()
    run.scheduler.step()
    run.step += 1
    run.batch_in_epoch += 1
    return loss, extra


class Meter:
    """The images per second of the steps since the last log record."""

    def __init__(self) -> None:
        self.start, self.images = time.perf_counter(), 0

    def rate(self) -> float:
        now = time.perf_counter()
        rate = self.images / max(now - self.start, 1e-9)
        self.start, self.images = now, 0
        return rate


def log_step(run: Run, loss: torch.Tensor, extra: dict, meter: Meter, train_stream: ShardStream) -> None:
    """The ``metrics.jsonl`` record of a step."""
    run.last_log = {"step": run.step, "epoch": run.epoch, "loss": loss.item(), **extra,
                    "lr": run.scheduler.get_last_lr()[0], "precision": "bf16" if run.autocast else "fp32",
                    "images_per_s": meter.rate(), "skipped": train_stream.error_counts()}
    run.log(run.last_log)


def train_pass(run: Run, loader, stages: Stages, stop: list[int], bar: tqdm) -> int:
    """The steps of one pass over the loader (an epoch, or its rest); stops at max_steps or on a stop
    request. Returns the batches it took."""
    s = run.settings
    taken = 0
    for batch in loader:
        loss, extra = train_step(run, batch)
        taken += 1
        stages.meter.images += len(batch["image"])
        bar.update(1)
        bar.set_postfix(loss=f"{loss.item():.4f}", epoch=run.epoch)
        if run.step % s.log_every == 0 or run.step == s.max_steps:
            log_step(run, loss, extra, stages.meter, stages.train_stream)
        if run.step % s.eval_every == 0:
            run_validation(run, stages.val_loader)
        if run.step % s.checkpoint_every == 0:
            save_run(run, stages.train_stream, stages.manifests)
        if run.step >= s.max_steps or stop:
            break
    return taken


@dataclass
class Stages:
    """What the loop feeds and writes: the training stream, the validation loader, the manifests, the meter."""

    train_stream: ShardStream
    val_loader: object
    manifests: list[dict]
    meter: Meter = field(default_factory=Meter)


def make_stages(run: Run) -> Stages:
    s = run.settings
    train_stream = ShardStream(run.shards, "train", s.val_fraction, run.classes, augment_of(s),
                               s.shuffle_buffer, s.seed, soft_label_px=s.soft_label_px)
    val_stream = ShardStream(run.shards, "val", s.val_fraction, run.classes, rank=0, world_size=1)  # rank 0: all of it
    return Stages(train_stream, make_loader(val_stream, s.batch_size, 0, drop_last=False),
                  describe_manifests(s.shards))


def train_until_done(run: Run, stages: Stages, stop: list[int]) -> None:
    """Epoch after epoch until max_steps or a stop request; resumes mid-epoch where the run stopped."""
    s = run.settings
    stages.meter = Meter()
    bar = progress_bar(total=s.max_steps, initial=run.step, desc="fit", unit="step", disable=not run.is_main,
                       dynamic_ncols=True)
    while run.step < s.max_steps and not stop:
        stages.train_stream.set_epoch(run.epoch, run.batch_in_epoch, s.batch_size)
        loader = make_loader(stages.train_stream, s.batch_size, s.num_workers, drop_last=True,
                             generator=torch.Generator().manual_seed(s.seed * 1000003 + run.epoch))
        first_of_epoch = run.batch_in_epoch == 0
        taken = train_pass(run, loader, stages, stop, bar)
        if run.step >= s.max_steps or stop:
            break
        if taken == 0 and first_of_epoch:
            raise DataSourceError(str(s.shards[0]), "an epoch gave no full training batch "
                                  f"(batch_size {s.batch_size}; skipped: {stages.train_stream.error_counts()})")
        run.epoch, run.batch_in_epoch = run.epoch + 1, 0
    bar.close()


def fit(settings: Settings, resume: bool = False, command: str | None = None) -> FitResult:
    """Train (or resume) the run in ``settings.run_dir``; see the module docstring."""
    command = command or shlex.join([os.path.basename(sys.executable), *sys.argv])
    run = start_run(settings, resume, command)
    stages = make_stages(run)
    prepare_run_dir(run, resume)
    run.net.train()
    with stop_requests() as stop:  # SIGTERM: checkpoint after this step and return
        train_until_done(run, stages, stop)
    stopped = bool(stop) and run.step < settings.max_steps
    if not stopped and (run.step > run.start_step or not run.val) and run.validated_at != run.step:  # once per step
        run_validation(run, stages.val_loader)
    save_run(run, stages.train_stream, stages.manifests)
    if run.world > 1:
        torch.distributed.barrier()
    return FitResult(run.run_dir, run.run_dir / CHECKPOINT_NAME, run.start_step, run.step, run.num_classes,
                     run.last_log, run.val, stopped)
