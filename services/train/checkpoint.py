"""Checkpoints of a run: save, load, resume, fine-tune from one, and the servable graph of one.

A checkpoint (``checkpoint.pt``, format ``CHECKPOINT_FORMAT``) holds the
weights, the optimiser and scheduler states, the step and the position in
the epoch, the RNG states, the settings, the pose classes, the mean pose,
the manifests trained on and the commands that made the run.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from services.train.config import Settings
from services.train.graph import ExportGraph
from services.train.models import APPENDABLE, GROWABLE, PoseNet, build_model
from shared.clustering import PoseClasses
from shared.errors import DataSourceError, InvalidInputError
from shared.modelcard import MAX_TOP_K
from shared.shards import sha256_file

CHECKPOINT_NAME = "checkpoint.pt"
CHECKPOINT_FORMAT = 1
#: Settings a resumed run may not change: they define the data, the classes or the model.
LOCKED_ON_RESUME = ("shards", "arch", "head", "num_classes", *GROWABLE, "seed", "batch_size", "val_fraction",
                    "roll_prob", "tilt_deg", "init_from")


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
