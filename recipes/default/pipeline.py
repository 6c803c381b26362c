"""The steps of ``all`` (synthesise, fit, lift, fine-tune, evaluate, export, the regressor baseline) and
``sweep``, over the recipe's ROOT:

- ROOT/shards: the synthetic training set (paper section 3);
- ROOT/train: the model (config ``fit``: the hybrid head, classes plus a 2D branch) on the synthetic
  images alone (the paper's protocol, plus camera roll);
- ROOT/lifted: the real pool photos, cut out with the normalisation box and labelled with the
  best-fitting class of ROOT/train (``services.train.lift``);
- ROOT/finetune: ROOT/train trained further on the lifted photos mixed with some synthetic shards
  (config ``finetune``);
- ROOT/eval_*.json: each run exported as it ships, on the held-out real photos (with the mean-pose
  baseline and, for a hybrid run, its class means alone) and on the synthetic validation split.
"""

from __future__ import annotations

import json
from pathlib import Path

from services.train.export import export_model

from recipes.default.context import Recipe
from recipes.default.stages import (eval_real, eval_synthetic, export, fit_run, lift_photos, real_errors,
                                    serve_int8, set_reproduce, synth)

#: The commands that make the default model from a fresh checkout (the card's ``reproduce``).
REPRODUCE = ["python -m scripts.make_sample_data  # the 500 held-out validation ids",
             "python -m recipes.default.recipe all  # synth, fit, lift, finetune, eval, export (each step resumable)"]
#: The runs that ``eval`` measures: the synthetic-only run and its fine-tuned successor.
RUNS = ("train", "finetune")


def synth_step(recipe: Recipe) -> None:
    synth(recipe, recipe.root / "shards")


def fit_step(recipe: Recipe, base: Path | None = None, overrides: dict | None = None) -> Path:
    """A run of config ``fit`` (plus ``overrides``) on ROOT/shards in BASE/train (BASE: default ROOT)."""
    base = base or recipe.root
    return fit_run(base / "train", {"shards": [recipe.root / "shards"], **recipe.cfg["fit"], **(overrides or {})})


def lift_step(recipe: Recipe, base: Path | None = None) -> None:
    """The pool photos labelled with the classes of BASE/train, in BASE/lifted."""
    base = base or recipe.root
    lift_photos(recipe, base / "train", base / "lifted")


def finetune_step(recipe: Recipe, base: Path | None = None, overrides: dict | None = None) -> Path:
    """BASE/train trained further on BASE/lifted and the first few synthetic shards, in BASE/finetune."""
    base, tune = base or recipe.root, dict(recipe.cfg["finetune"])
    synthetic = sorted((recipe.root / "shards").glob("shard-*.tar"))[:tune.pop("synthetic_shards")]
    options = {**recipe.cfg["fit"], **tune, **(overrides or {}), "init_from": base / "train",
               "shards": [base / "lifted", *synthetic]}
    return fit_run(base / "finetune", options)


def card_metrics(root: Path, run_name: str) -> Path:
    """A run's real-photo and synthetic results merged into one file for the card (empty evaluations dropped)."""
    merged = {}
    for name in (f"eval_{run_name}.json", f"eval_{run_name}_classes.json", f"eval_{run_name}_synthetic.json"):
        if (root / name).exists():
            results = json.loads((root / name).read_text())["results"]
            merged.update({k: v for k, v in results.items() if v.get("samples", 0) > 0})
    path = root / f"card_metrics_{run_name}.json"
    path.write_text(json.dumps({"results": merged}, indent=1))
    return path


def export_run(recipe: Recipe, out: Path, run_name: str, refine: bool = True, weights: bool = False) -> None:
    """One of the recipe's RUNS to ``out``, its card carrying the run's metrics (``card_metrics``) and the
    commands that reproduce it (``REPRODUCE``)."""
    export(recipe, recipe.root / run_name, out, recipe.cfg["model_ids"][run_name],
           card_metrics(recipe.root, run_name), refine, weights)
    set_reproduce(out, REPRODUCE)


def export_step(recipe: Recipe) -> None:
    """The run of config ``ship`` to the model folder, with its torch weights (weights.pt), served int8
    with config ``quantize`` (``serve_int8``)."""
    export_run(recipe, recipe.model_dir, recipe.cfg["ship"], weights=True)
    serve_int8(recipe, recipe.model_dir)


def eval_step(recipe: Recipe) -> None:
    """Each of RUNS that has a checkpoint, exported to a scratch folder first (what ships, the ONNX graph,
    is what is measured) and measured on the held-out photos and the synthetic validation split."""
    root = recipe.root
    for run_name in RUNS:
        if not (root / run_name / "checkpoint.pt").exists():
            continue
        scratch = root / f"model_{run_name}"
        export_run(recipe, scratch, run_name)
        eval_real(recipe, scratch, root / f"eval_{run_name}.json", baseline=True, baseline_shards=(root / "shards",))
        if recipe.cfg["fit"]["head"] == "hybrid":  # the same network answering with its class means alone
            export_run(recipe, root / f"model_{run_name}_classes", run_name, refine=False)
            eval_real(recipe, root / f"model_{run_name}_classes", root / f"eval_{run_name}_classes.json")
        eval_synthetic(scratch, root / "shards", root / f"eval_{run_name}_synthetic.json")


def regressor_step(recipe: Recipe) -> None:
    """The holistic regressor baseline: same data and backbone, fit, exported and evaluated on real photos."""
    root = recipe.root
    fit_run(root / "train_regressor", {"shards": [root / "shards"], **recipe.cfg["fit"], **recipe.cfg["regressor"]})
    export_model(root / "train_regressor", root / "model_regressor")  # the bare graph: no flip, no zoom
    eval_real(recipe, root / "model_regressor", root / "eval_regressor.json")


def short_budget(steps: int) -> dict:
    """fit overrides for a sweep run of ``steps`` steps: the whole cosine schedule, 10 % warm-up, one validation."""
    return {"max_steps": steps, "decay_steps": steps, "warmup_steps": max(1, steps // 10), "eval_every": steps,
            "checkpoint_every": max(1, steps // 2)}


def sweep_step(recipe: Recipe) -> list[dict]:
    """K and the architecture, chosen on the held-out real photos (config ``sweep``; after ``synth``).

    Each candidate (arch, K) goes through both stages at a short budget of steps (a candidate may set its
    own: the same wall-clock for a slower network), in ROOT/sweep/NAME, and is exported as the recipe ships
    it and evaluated on the held-out photos, with its class means alone beside it. Resumable like the
    steps it is made of (a finished evaluation is kept). Writes ROOT/sweep/summary.json and returns its
    rows, the lowest top-1 error first.
    """
    s, rows = recipe.cfg["sweep"], []
    for cand in s["candidates"]:
        base = recipe.root / "sweep" / cand["name"]
        model = {"arch": cand["arch"], "num_classes": cand["num_classes"]}
        steps = (cand.get("fit_steps", s["fit_steps"]), cand.get("finetune_steps", s["finetune_steps"]))
        fit_step(recipe, base, {**model, **short_budget(steps[0])})
        lift_step(recipe, base)
        finetune_step(recipe, base, {**model, **short_budget(steps[1])})
        for refine, name in ((True, "eval.json"), (False, "eval_classes.json")):
            if not (base / name).exists():
                folder = base / ("model" if refine else "model_classes")
                export(recipe, base / "finetune", folder, f"sweep-{cand['name']}", refine=refine)
                eval_real(recipe, folder, base / name)
        shipped, classes = real_errors(base / "eval.json"), real_errors(base / "eval_classes.json")
        rows.append({**cand, "fit_steps": steps[0], "finetune_steps": steps[1], "top1_px": shipped["top1"],
                     "class_means_top1_px": classes["top1"], "class_means_best_of_k_px": classes["oracle"]})
    rows.sort(key=lambda r: r["top1_px"])
    (recipe.root / "sweep" / "summary.json").write_text(json.dumps(rows, indent=1) + "\n")
    print("candidate | steps (fit + finetune) | top-1 px | class means top-1 px | class means best-of-k px")
    for r in rows:
        print(f"{r['name']} | {r['fit_steps']} + {r['finetune_steps']} | {r['top1_px']:.1f} | "
              f"{r['class_means_top1_px']:.1f} | {r['class_means_best_of_k_px']:.1f}")
    return rows
