"""The recipe's building blocks, each one call of a public function of ``services.synth`` or
``services.train``: synthesise, fit (or resume) a run, lift the real photos, export, evaluate, average.

Each writes under the recipe's ROOT and is resumable: synthesis and lift keep their complete shards and
write the missing ones, a fit continues from its last checkpoint, export and evaluation simply run again.
"""

from __future__ import annotations

import argparse
import json
import shlex
import signal
from pathlib import Path

from shared.modelcard import CARD_NAME
from shared.shards import write_json_atomic
from services.synth.local import run as synthesize_job
from services.train.average import average_checkpoints
from services.train.config import Settings
from services.train.checkpoint import CHECKPOINT_NAME, load_checkpoint, resume_settings, save_atomic, settings_changes
from services.train.evaluate import run_eval
from services.train.evaluation import read_metrics
from services.train.export import export_model
from services.train.lifted_graph import LIFTER_NAME, export_lifted
from services.train.lifting import RETARGET_SEGMENTS
from services.train.fit import fit
from services.train.lift import lift
from services.train.quantize import calibration_crops, quantize_model
from shared.sources import read_id_list

from recipes.default.context import Recipe

#: The exit status of a recipe whose fit was stopped by SIGTERM (after its checkpoint), as for the train CLI.
STOPPED_EXIT = 128 + signal.SIGTERM
#: The training CLI, as the card's commands name it.
TRAIN_CLI = ("python", "-m", "services.train")


def synth(recipe: Recipe, out: Path, overrides: dict | None = None) -> dict:
    """Config ``synthesis`` (plus ``overrides``) into the shard folder ``out``; returns the manifest."""
    s = {**recipe.cfg["synthesis"], **(overrides or {})}
    job = argparse.Namespace(
        mocap=recipe.sources(s["mocap"]), images=recipe.sources(s["images"]), num_poses=s["num_poses"],
        views_per_pose=s["views_per_pose"], seed=s["seed"], shard_size=s["shard_size"], max_images=None,
        no_mirror=False, exclude_ids=recipe.repo_path(s["exclude_ids"]), workers=s["workers"], out=out,
        contact_sheet=None, mosaic_sheet=None)
    print(f"synth: {s['num_poses']} poses x {s['views_per_pose']} views into {out}", flush=True)
    return synthesize_job(job)


def cli_options(options: dict) -> list[str]:
    """Settings fields -> the ``fit`` options that give them (``--max-steps 3000``, ``--shards A B``)."""
    args: list[str] = []
    for key, value in options.items():
        args += ["--" + key.replace("_", "-"), *map(str, value if isinstance(value, list) else [value])]
    return args


def fit_run(run_dir: Path, options: dict) -> Path:
    """A run of ``options`` (Settings fields) in ``run_dir``, or its resumption where ``run_dir`` holds a
    checkpoint; SystemExit, naming them, when that run was started with other settings (the config changed
    since; the run is left as it is), and STOPPED_EXIT when SIGTERM stopped it (its checkpoint written: run
    the step again to go on). Returns the checkpoint."""
    if (run_dir / CHECKPOINT_NAME).exists():
        refuse_changed_settings(run_dir, options)
        settings = resume_settings(run_dir)
        command = shlex.join([*TRAIN_CLI, "fit", "--resume", "--run-dir", str(run_dir)])
        result = fit(settings, resume=True, command=command)
    else:
        settings = Settings(**{**options, "run_dir": run_dir})
        command = shlex.join([*TRAIN_CLI, "fit", "--run-dir", str(run_dir), *cli_options(options)])
        result = fit(settings, command=command)
    if result.stopped:
        print(f"stopped by SIGTERM at step {result.step} of {settings.max_steps}, checkpoint written; "
              "run the step again to continue", flush=True)
        raise SystemExit(STOPPED_EXIT)
    return result.checkpoint


def refuse_changed_settings(run_dir: Path, options: dict) -> None:
    """SystemExit when the run in ``run_dir`` was started with settings other than ``options``: resumed
    as it is, it would finish under its old settings while its card named the config of today."""
    changed = settings_changes(load_checkpoint(run_dir)["settings"], options)
    if changed:
        what = "; ".join(f"{k}: {old!r} in the run, {new!r} now" for k, (old, new) in changed.items())
        raise SystemExit(f"error: {run_dir} was started with other settings than the config gives ({what}). "
                         "Put the config back to finish it, or move the folder aside to start it again.")


def lift_photos(recipe: Recipe, classes: Path, out: Path, fix_sides_px: float | None = None) -> dict:
    """The pool photos (config ``synthesis.images``, the held-out ones left out) labelled with the classes
    of ``classes`` (a run folder or a weights.pt) into ``out``; with ``fix_sides_px``, their sides corrected
    by the shipped model's answers (``services.train.lift``). Returns the manifest."""
    fix = {"fix_sides": recipe.model_dir, "fix_sides_px": fix_sides_px} if fix_sides_px else {}
    print(f"lift: the pool photos with the classes of {classes} into {out}", flush=True)
    return lift(recipe.sources(recipe.cfg["synthesis"]["images"]), classes, out, recipe.held_out_ids,
                recipe.cfg["lift"]["shard_size"], **fix)


def export(recipe: Recipe, checkpoint: Path, out: Path, model_id: str, metrics: Path | None = None,
           refine: bool = True, weights: bool = False, lifting: dict | None = None) -> dict:
    """Export the run ``checkpoint`` to ``out`` as the config serves it (config ``flip_test``, and
    ``test_zoom``, default 1: none), the card's metrics from the eval results ``metrics``; ``refine=False``:
    a hybrid run's class means alone (id suffix -class-means); ``weights``: also weights.pt, the start for
    fine-tuning; ``lifting`` (the card's ``lifting`` and the lifter's ``path``): the graph lifts its 2D to
    3D with that lifter, as the shipped model does. Returns the card."""
    print(f"export: {checkpoint} to {out}", flush=True)
    figures = read_metrics(metrics) if metrics else None
    flip, zoom = bool(recipe.cfg.get("flip_test")), recipe.cfg.get("test_zoom", 1.0)
    if lifting is not None:
        lengths = lifting.get("segment_lengths_mm")
        return export_lifted(checkpoint, lifting["path"], out, lifting["alpha"], flip, zoom, model_id, weights,
                             lifting["keep_top1_2d"], metrics=figures, mean_top1=lifting.get("mean_top1", False),
                             segment_lengths=None if lengths is None else [lengths[n] for n in RETARGET_SEGMENTS])
    return export_model(checkpoint, out, metrics=figures, model_id=model_id + ("" if refine else "-class-means"),
                        refine=refine, flip=flip, weights=weights, zoom=zoom)


def eval_real(recipe: Recipe, model: Path, out: Path, baseline: bool = False,
              baseline_shards: tuple[Path, ...] = ()) -> dict:
    """The model folder ``model`` on the held-out real photos (with ``baseline``, the mean pose beside it,
    from ``baseline_shards`` or else the model's weights.pt), results in ``out``; returns them."""
    return evaluate(out, model_dir=model, baseline=baseline, baseline_shards=list(baseline_shards),
                    lsp=recipe.held_out_lsp, include_ids=recipe.held_out_ids)


def eval_synthetic(model: Path, shards: Path, out: Path) -> dict:
    """The model folder ``model`` on the validation split of the synthetic ``shards``, results in ``out``."""
    return evaluate(out, model_dir=model, shards=[shards], split="val")


def evaluate(out: Path, **what) -> dict:
    """``services.train.evaluate.run_eval`` of ``what`` with the training CLI's defaults; prints the table."""
    defaults = Settings()
    report = run_eval(out=out, val_fraction=defaults.val_fraction, batch_size=defaults.eval_batch_size,
                      k=defaults.oracle_k, device=defaults.device, **what)
    print(report["table"], flush=True)
    return report["results"]


def average(checkpoints: list[Path], out: Path) -> Path:
    """One checkpoint in ``out`` whose weights are the mean of ``checkpoints``' (``services.train.average``)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    save_atomic(average_checkpoints([load_checkpoint(c) for c in checkpoints]), out)
    return out


def real_errors(path: Path, key: str | None = None) -> dict[str, float]:
    """{"top1", "oracle"}: the 13-joint 2D errors (px) of model ``key`` in the eval results ``path`` (None:
    of the one model there)."""
    results = json.loads(path.read_text())["results"]
    (result,) = results.values() if key is None else [results[key]]
    return {which: groups["all"] for which, groups in result["pose_2d_px"].items()}


def serve_int8(recipe: Recipe, model_dir: Path) -> dict | None:
    """With config ``quantize`` ({"count", "seed", "method"} of ``services.train quantize``), the model
    folder's graph replaced by its int8 copy, calibrated on crops of the photos of config ``eval_lsp`` less
    the held-out ones; returns the new card (None without the config). The card's metrics stay the float
    graph's, as its ``derived`` entry says."""
    q = recipe.cfg.get("quantize")
    if not q:
        return None
    crops = calibration_crops(recipe.held_out_lsp, q.get("count", 200), q.get("seed", 0),
                              exclude_ids=set(read_id_list(recipe.held_out_ids)))
    card = quantize_model(model_dir, model_dir, crops, method=q.get("method", "minmax"))
    print(f"quantize: {model_dir} served int8 (version {card['version']}, from {card['derived']['from_version']})",
          flush=True)
    return card


def set_reproduce(model: Path, commands: list[str]) -> None:
    """The card of ``model`` names the commands that reproduce it, beside the training command it records."""
    card_path = model / CARD_NAME
    card = json.loads(card_path.read_text())
    card["training"]["reproduce"] = commands
    write_json_atomic(card_path, card)


def shipped_lifting(model_dir: Path) -> dict | None:
    """The shipped card's ``lifting`` with its lifter's ``path``, for ``export``; None for a graph without one."""
    lifting = json.loads((model_dir / CARD_NAME).read_text()).get("lifting")
    return None if lifting is None else {**lifting, "path": model_dir / LIFTER_NAME}
