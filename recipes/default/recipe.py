"""The default model's recipe: synthesise, fit, evaluate on held-out real photos, export.

    python -m recipes.default.recipe [synth|fit|eval|export|regressor|all] [--root DIR]

Every step is resumable: ``synth`` keeps complete shards and writes the
missing ones, ``fit`` continues from its last checkpoint, ``eval`` and
``export`` are cheap and simply run again. The steps write under --root
(default var/recipes/default); ``export`` writes models/default/.

The 500 validation images (recipes/default/val_ids.json, made by
scripts/make_sample_data.py) are kept out of the synthesis pool; the synth
step fails if any of them is in the pool, and ``eval`` measures the model on
exactly those real photos, cropped with the DESIGN normalisation box.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
CONFIG = HERE / "config.json"
MODEL_DIR = REPO / "models" / "default"


def run(cmd: list[str]) -> None:
    print("+", shlex.join(cmd), flush=True)
    subprocess.run(cmd, cwd=REPO, check=True)


def with_data(specs: list[str], data: Path) -> list[str]:
    """``FORMAT:REL`` -> ``FORMAT:DATA/REL``."""
    return [f"{fmt}:{data / rel}" for fmt, _, rel in (s.partition(":") for s in specs)]


def synth(cfg: dict, root: Path) -> None:
    s, data = cfg["synthesis"], (REPO / cfg["data"]).resolve()
    run([sys.executable, "-m", "services.synth.local",
         "--mocap", *with_data(s["mocap"], data), "--images", *with_data(s["images"], data),
         "--exclude-ids", str(REPO / s["exclude_ids"]), "--num-poses", str(s["num_poses"]),
         "--views-per-pose", str(s["views_per_pose"]), "--seed", str(s["seed"]),
         "--shard-size", str(s["shard_size"]), "--workers", str(s["workers"]), "--out", str(root / "shards")])


def fit(cfg: dict, root: Path, run_name: str = "train", overrides: dict | None = None) -> None:
    run_dir = root / run_name
    cmd = [sys.executable, "-m", "services.train", "fit"]
    if (run_dir / "checkpoint.pt").exists():
        cmd += ["--resume", "--run-dir", str(run_dir)]
    else:
        cmd += ["--shards", str(root / "shards"), "--run-dir", str(run_dir)]
        for key, value in {**cfg["fit"], **(overrides or {})}.items():
            cmd += ["--" + key.replace("_", "-"), str(value)]
    run(cmd)


def regressor(cfg: dict, root: Path) -> None:
    """The holistic regressor baseline: same data and backbone, fit, export and evaluated on real photos."""
    fit(cfg, root, "train_regressor", cfg["regressor"])
    model = root / "model_regressor"
    run([sys.executable, "-m", "services.train", "export", "--checkpoint", str(root / "train_regressor"),
         "--out", str(model)])
    run([sys.executable, "-m", "services.train", "eval", "--model", str(model),
         "--lsp", str((REPO / cfg["data"]).resolve() / "lspet"),
         "--include-ids", str(REPO / cfg["synthesis"]["exclude_ids"]), "--out", str(root / "eval_regressor.json")])


REPRODUCE = ["python -m scripts.make_sample_data  # the 500 held-out validation ids",
             "python -m recipes.default.recipe all  # synth, fit, eval, export (each step resumable)"]


def card_metrics(root: Path) -> Path:
    """Real-photo and synthetic results merged into one file for the card (empty evaluations dropped)."""
    merged = {}
    for name in ("eval.json", "eval_synthetic.json"):
        if (root / name).exists():
            results = json.loads((root / name).read_text())["results"]
            merged.update({k: v for k, v in results.items() if v.get("samples", 0) > 0})
    path = root / "card_metrics.json"
    path.write_text(json.dumps({"results": merged}, indent=1))
    return path


def export(cfg: dict, root: Path, out: Path) -> None:
    run([sys.executable, "-m", "services.train", "export", "--checkpoint", str(root / "train"),
         "--out", str(out), "--model-id", cfg["model_id"], "--metrics", str(card_metrics(root))])
    # The card names the commands that reproduce this model, beside the training command it records.
    card_path = out / "model.json"
    card = json.loads(card_path.read_text())
    card["training"]["reproduce"] = REPRODUCE
    card_path.write_text(json.dumps(card, indent=2, sort_keys=True) + "\n")


def evaluate(cfg: dict, root: Path) -> None:
    # Export to a scratch folder first: what ships (the ONNX graph) is what is measured.
    scratch = root / "model"
    export(cfg, root, scratch)
    data = (REPO / cfg["data"]).resolve()
    # The held-out real photos (what the model card reports), with the training mean pose beside them.
    run([sys.executable, "-m", "services.train", "eval", "--model", str(scratch), "--baseline",
         "--shards", str(root / "shards"), "--lsp", str(data / "lspet"),
         "--include-ids", str(REPO / cfg["synthesis"]["exclude_ids"]), "--out", str(root / "eval.json")])
    # The synthetic validation split (MoCap poses held out of training), for comparison.
    run([sys.executable, "-m", "services.train", "eval", "--model", str(scratch), "--baseline",
         "--shards", str(root / "shards"), "--split", "val", "--out", str(root / "eval_synthetic.json")])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("step", nargs="?", default="all", choices=("synth", "fit", "eval", "export", "regressor", "all"))
    parser.add_argument("--root", type=Path, default=REPO / "var" / "recipes" / "default")
    args = parser.parse_args(argv)
    cfg = json.loads(CONFIG.read_text())
    root = args.root.resolve()
    steps = ("synth", "fit", "eval", "export", "regressor") if args.step == "all" else (args.step,)
    for step in steps:
        if step == "synth":
            synth(cfg, root)
        elif step == "fit":
            fit(cfg, root)
        elif step == "eval":
            evaluate(cfg, root)
        elif step == "regressor":
            regressor(cfg, root)
        else:
            export(cfg, root, MODEL_DIR)


if __name__ == "__main__":
    main()
