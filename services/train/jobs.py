"""RQ job functions of the train service (queue ``train``).

Plain importable functions taking the same options as the CLI, so that
``Queue("train").enqueue("services.train.jobs.fit_job", shards=[...], ...)``
runs a training on any worker (``rq worker train``). Each returns a
JSON-friendly dict, the job's result.
"""

from __future__ import annotations

import json
from pathlib import Path

from services.train.config import Settings

QUEUE = "train"


def _command(name: str, options: dict) -> str:
    return f"rq:{QUEUE}:services.train.jobs.{name}({json.dumps(options, sort_keys=True, default=str)})"


def fit_job(resume: bool = False, **options) -> dict:
    """Train or resume a run; ``options`` are Settings fields (``run_dir``, ``shards``, ...)."""
    from services.train.checkpoint import resume_settings
    from services.train.fit import fit

    if resume:
        settings = resume_settings(options.pop("run_dir", Settings().run_dir), options)
    else:
        settings = Settings(**options)
    return fit(settings, resume=resume, command=_command("fit_job", {"resume": resume, **options})).to_dict()


def eval_job(**options) -> dict:
    """Evaluate; ``options`` are those of ``services.train.evaluate.run_eval`` (paths as strings allowed)."""
    from services.train.evaluate import run_eval

    paths = ("model_dir", "checkpoint", "lsp", "include_ids", "exclude_ids", "out")
    options = {k: Path(v) if k in paths and v is not None else v for k, v in options.items()}
    for key in ("shards", "baseline_shards"):
        if key in options:
            options[key] = [Path(s) for s in options[key]]
    return run_eval(**options)


def export_job(checkpoint: str, out_dir: str, metrics: dict | None = None, model_id: str | None = None) -> dict:
    """Export a checkpoint to ``out_dir``; returns the model card."""
    from services.train.export import export_model

    return export_model(checkpoint, out_dir, metrics=metrics, model_id=model_id)
