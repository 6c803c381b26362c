"""The training CLI: ``python -m services.train {fit,eval,export,lift,average,quantize,optimize}``.

``fit`` takes one option per field of ``config.Settings`` (``--batch-size``,
``--shards DIR [DIR ...]``, ...); an option not given falls back to the
environment (``TRAIN_*``) and then to the Settings default, except under
``--resume``, where it falls back to the resumed run's own settings.
Domain errors end the command with a one-line message and exit status 2:
this is the one place the CLI maps them.
"""

from __future__ import annotations

import argparse
import json
import shlex
import signal
import sys
import types
import typing
from pathlib import Path

from pydantic import ValidationError

from services.common.cli import source_arg
from services.train.config import Settings
from services.train.heldout import add_heldout_options, run_heldout_from_args
from services.train.quantize import add_parsers as add_speed_parsers, run_command as run_speed_command
from shared.errors import PoseError


def _add_settings_options(parser: argparse.ArgumentParser, only: tuple[str, ...] | None = None) -> None:
    """One option per Settings field, with no default (so that "not given" is visible)."""
    for name, field in Settings.model_fields.items():
        if only is not None and name not in only:
            continue
        ann = field.annotation
        kwargs: dict = {"default": argparse.SUPPRESS, "help": field.description or f"default: {field.default}"}
        args = typing.get_args(ann)
        if typing.get_origin(ann) is list:
            kwargs.update(nargs="+", type=args[0])
        elif typing.get_origin(ann) is typing.Literal:
            kwargs.update(choices=args)
        elif typing.get_origin(ann) in (typing.Union, types.UnionType):
            kwargs["type"] = next(a for a in args if a is not type(None))
        else:
            kwargs["type"] = ann
        parser.add_argument("--" + name.replace("_", "-"), dest=name, **kwargs)


def _add_eval_parser(sub: argparse._SubParsersAction) -> None:
    """The ``eval`` command's options."""
    p_eval = sub.add_parser("eval", help="evaluate a model, a checkpoint and/or the baselines")
    p_eval.add_argument("--model", type=Path, help="model directory (model.onnx + model.json)")
    p_eval.add_argument("--checkpoint", type=Path, help="a checkpoint.pt (or its run directory)")
    p_eval.add_argument("--baseline", action="store_true", help="also the training-set mean pose")
    p_eval.add_argument("--baseline-shards", type=Path, nargs="+", default=[], metavar="DIR",
                        help="the shards whose train split gives the mean pose (default: --checkpoint's, "
                             "else --shards); they are not evaluated on")
    p_eval.add_argument("--mediapipe", action="store_true",
                        help="also MediaPipe BlazePose (needs its own venv: scripts/mediapipe_baseline.sh)")
    p_eval.add_argument("--split", choices=("train", "val", "all"), default="val", help="shard split")
    p_eval.add_argument("--lsp", type=Path, help="a real image set in LSP format (images/ + joints.mat)")
    p_eval.add_argument("--include-ids", type=Path, help="JSON file: evaluate only these ids")
    p_eval.add_argument("--exclude-ids", type=Path, help="JSON file: leave these ids of --lsp out")
    p_eval.add_argument("--out", type=Path, help="write the results as JSON here")
    _add_settings_options(p_eval, ("shards", "val_fraction", "eval_batch_size", "oracle_k", "device"))
    add_heldout_options(p_eval)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m services.train", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p_fit = sub.add_parser("fit", help="train (or resume) a run")
    _add_settings_options(p_fit)
    p_fit.add_argument("--resume", action="store_true", help="continue the run in --run-dir from its checkpoint")

    _add_eval_parser(sub)

    p_exp = sub.add_parser("export", help="export a checkpoint to model.onnx + model.json")
    p_exp.add_argument("--checkpoint", type=Path, required=True, help="a checkpoint.pt (or its run directory)")
    p_exp.add_argument("--out", type=Path, required=True, help="model directory to write")
    p_exp.add_argument("--metrics", type=Path, help="eval results JSON to put in the card")
    p_exp.add_argument("--no-refine", dest="refine", action="store_false",
                       help="hybrid head: serve the class means, not the 2D branch (for comparison)")
    p_exp.add_argument("--flip-test", dest="flip", action="store_true",
                       help="class heads: also run on the mirrored image and average (twice the compute)")
    p_exp.add_argument("--zoom", type=float, default=1.0,
                       help="run the network on the crop's centre enlarged this many times (the box made tighter; "
                            "rounded to a whole even side: 1.1 is 242 px) and map its 2D answer back")
    p_exp.add_argument("--weights", action="store_true",
                       help="also write weights.pt: the torch weights and classes, a start for fit --init-from")
    _add_settings_options(p_exp, ("model_id",))

    p_lift = sub.add_parser("lift", help="real 2D-annotated photos -> training shards of a run's pose classes")
    p_lift.add_argument("--images", type=source_arg, nargs="+", required=True, metavar="FORMAT:PATH",
                        help="image sources: lsp:DIR, coco:JSON, mpii:JSON")
    p_lift.add_argument("--classes", type=Path, required=True,
                        help="a run directory, its classes.npz, or a checkpoint such as models/default/weights.pt")
    p_lift.add_argument("--out", type=Path, required=True, help="shard folder to write")
    p_lift.add_argument("--exclude-ids", type=Path, help="JSON list of ids to leave out (held-out photos)")
    p_lift.add_argument("--shard-size", type=int, default=500, help="samples per shard")
    p_lift.add_argument("--fix-sides", type=Path, metavar="MODEL_DIR",
                        help="a model folder whose answers decide which annotations' legs or arms to swap")
    p_lift.add_argument("--fix-sides-px", type=float, default=20.0,
                        help="swap a group when the swapped annotation is this much closer to the answer (px)")

    p_avg = sub.add_parser("average", help="one checkpoint whose weights are the mean of several runs' weights")
    p_avg.add_argument("--checkpoints", type=Path, nargs="+", required=True, metavar="CKPT",
                       help="checkpoint.pt files (or run directories) of one network and one set of classes; "
                            "the first gives the settings, classes and history")
    p_avg.add_argument("--out", type=Path, required=True, help="the checkpoint file to write (for export, eval, "
                                                                "fit --init-from)")
    add_speed_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = vars(build_parser().parse_args(argv))
    command = shlex.join(["python", "-m", "services.train", *argv])
    try:
        return _run(args.pop("command"), args, command)
    except (PoseError, ValidationError) as e:  # bad data or bad settings: a message, not a traceback
        print(f"error: {e}", file=sys.stderr)
        return 2


#: The exit status of a fit stopped by SIGTERM (after its checkpoint), as a process ended by it reads.
STOPPED_EXIT = 128 + signal.SIGTERM


def _run_eval(args: dict) -> int:
    """``eval``: the held-out-subject 3D table (``--heldout-3d``), then the 2D table where 2D data is named."""
    from services.train.evaluate import run_eval

    defaults = Settings()
    if args["heldout_3d"] is not None:
        from services.train.fit import resolve_device

        print(run_heldout_from_args(args, str(resolve_device(args.get("device", defaults.device))))["table"])
        if "shards" not in args and args["lsp"] is None:
            return 0
    report = run_eval(
        model_dir=args["model"], checkpoint=args["checkpoint"], baseline=args["baseline"],
        shards=args.get("shards", defaults.shards), split=args["split"], baseline_shards=args["baseline_shards"],
        val_fraction=args.get("val_fraction", defaults.val_fraction), lsp=args["lsp"],
        include_ids=args["include_ids"], exclude_ids=args["exclude_ids"], out=args["out"],
        batch_size=args.get("eval_batch_size", defaults.eval_batch_size),
        k=args.get("oracle_k", defaults.oracle_k),
        device=args.get("device", defaults.device), mediapipe=args["mediapipe"])
    print(report["table"])
    print(json.dumps(report["results"]))
    return 0


def _run(name: str, args: dict, command: str) -> int:
    if name == "fit":
        from services.train.checkpoint import resume_settings
        from services.train.fit import fit

        resume = args.pop("resume")
        if resume:
            settings = resume_settings(args.pop("run_dir", Settings().run_dir), args)
        else:
            settings = Settings(**args)
        result = fit(settings, resume=resume, command=command)
        print(json.dumps(result.to_dict(), default=str))
        if result.stopped:
            print(f"stopped by SIGTERM at step {result.step} of {settings.max_steps}, checkpoint written; "
                  f"continue with: python -m services.train fit --resume --run-dir {settings.run_dir}", file=sys.stderr)
            return STOPPED_EXIT
        return 0
    if name == "eval":
        return _run_eval(args)
    if name == "lift":
        from services.train.lift import lift

        manifest = lift(args["images"], args["classes"], args["out"], args["exclude_ids"], args["shard_size"],
                        args["fix_sides"], args["fix_sides_px"])
        print(json.dumps(manifest["counts"], default=str))
        return 0
    if name == "average":
        from services.train.average import average_checkpoints
        from services.train.checkpoint import load_checkpoint, save_atomic

        averaged = average_checkpoints([load_checkpoint(c) for c in args["checkpoints"]])
        args["out"].parent.mkdir(parents=True, exist_ok=True)
        save_atomic(averaged, args["out"])
        print(json.dumps({"out": str(args["out"]), "averaged": [str(c) for c in args["checkpoints"]]}))
        return 0
    if name in ("quantize", "optimize"):
        print(json.dumps(run_speed_command(name, args)))
        return 0
    from services.train.evaluation import read_metrics
    from services.train.export import export_model

    metrics = read_metrics(args["metrics"]) if args.get("metrics") else None
    card = export_model(args["checkpoint"], args["out"], metrics=metrics,
                        model_id=args.get("model_id", Settings().model_id), refine=args.get("refine", True),
                        flip=args.get("flip", False), weights=args.get("weights", False),
                        zoom=args.get("zoom", 1.0))
    print(json.dumps({k: card[k] for k in ("id", "version", "architecture", "head", "num_classes", "top_k")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
