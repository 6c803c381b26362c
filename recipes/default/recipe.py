"""The default model's recipe: synthesise, fit, evaluate on held-out real photos, export.

    python -m recipes.default.recipe [synth|fit|lift|finetune|eval|export|heldout3d|regressor|all|sweep|extend|park|
        reexport]
        [--root DIR] [--attempt N]

Steps:
- ``synth``: the synthetic training set (paper section 3), shards in ROOT/shards.
- ``fit``: the model (config ``fit``: the hybrid head, classes plus a 2D
  branch) on the synthetic images alone (the paper's protocol, plus camera
  roll), run ROOT/train.
- ``lift``: the real pool photos, cut out with the DESIGN box and labelled
  with the best-fitting class of ``fit`` (``services.train.lift``), in ROOT/lifted.
- ``finetune``: ``fit``'s model trained further on the lifted photos mixed
  with some synthetic shards (config ``finetune``), run ROOT/finetune.
- ``eval``: each of the two runs, exported as it ships (config ``flip_test``),
  on the held-out real photos (with the mean-pose baseline; a hybrid run also
  with its class means alone) and on the synthetic validation split.
- ``export``: the run named by config ``ship`` to models/default/, with its
  torch weights (weights.pt: ``fit --init-from models/default/weights.pt``
  fine-tunes the default model on other data).
- ``heldout3d``: the shipped model's 3D answers on a MoCap subject and photos that training never saw
  (recipes/default/heldout3d.py), with the fixed-pose baselines, in ROOT/eval_heldout3d.json.
- ``regressor``: the holistic regressor baseline (synthetic images alone).
- ``sweep`` (not part of ``all``; after ``synth``): K and the architecture
  compared on the held-out real photos, each candidate of config ``sweep``
  through both stages at a short budget, in ROOT/sweep (``sweep``).
- ``extend`` (not part of ``all``): the shipped model trained further from
  its weights.pt (config ``extend``), shipped when it beats the shipped card
  on the held-out photos (``extend``). A round is deterministic, so one that
  was not shipped comes out the same when run again: ``--attempt N`` runs it
  once more with other seeds.
- ``park`` (not part of ``all``): an unfinished ``extend`` round kept in the
  repository, in recipes/default/carry/, for ``extend`` in the next checkout
  to continue (``park``).
- ``reexport`` (not part of ``all``): the shipped weights exported again as
  the config now serves them (``flip_test``, ``test_zoom``), measured and
  shipped in place of the old graph (``reexport``).

Every step is resumable: ``synth`` and ``lift`` keep complete shards and
write the missing ones, ``fit`` and ``finetune`` continue from their last
checkpoint, ``eval`` and ``export`` are cheap and simply run again (``sweep``
is made of these and resumes the same way). The steps
write under --root (default var/recipes/default); ``export`` writes
models/default/.

The 500 validation images (recipes/default/val_ids.json, made by
scripts/make_sample_data.py) are kept out of the synthesis pool and out of
the lifted photos; both steps fail if any of them gets in, and ``eval``
measures the models on exactly those real photos, cropped with the DESIGN
normalisation box.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from recipes.default.heldout3d import heldout3d
from shared.modelcard import CARD_NAME, WEIGHTS_NAME
from shared.shards import list_shards, sha256_file

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
CONFIG = HERE / "config.json"
#: The shipped model's folder, relative to the repo (``repo_commit`` leaves it out) and absolute.
MODEL_PATH = Path("models") / "default"
MODEL_DIR = REPO / MODEL_PATH
#: Unfinished ``extend`` rounds kept for the next checkout (``park``): ROOT, under var/, does not travel.
CARRY_DIR = HERE / "carry"
#: The files of a run directory that ``park`` keeps (the checkpoint, its log and its classes).
RUN_FILES = ("checkpoint.pt", "metrics.jsonl", "classes.npz")
#: The checkpoint of an ``extend`` round's run averaged with its start (config ``extend.average_with_start``).
AVERAGED_NAME = "averaged.pt"
#: How far ``extend --attempt N`` moves the round's seeds, per attempt after the first.
ATTEMPT_SEED_STRIDE = 1000


def run(cmd: list[str]) -> None:
    """Run one step's command; when it fails, the recipe ends with its exit status (the command said why;
    a fit stopped by SIGTERM continues when the step runs again)."""
    print("+", shlex.join(cmd), flush=True)
    code = subprocess.run(cmd, cwd=REPO).returncode
    if code:
        raise SystemExit(code)


def with_data(specs: list[str], data: Path) -> list[str]:
    """``FORMAT:REL`` -> ``FORMAT:DATA/REL``."""
    return [f"{fmt}:{data / rel}" for fmt, _, rel in (s.partition(":") for s in specs)]


def synth(cfg: dict, root: Path, out: Path | None = None, overrides: dict | None = None) -> None:
    """Config ``synthesis`` (plus ``overrides``) into ``out`` (default ROOT/shards)."""
    s, data = {**cfg["synthesis"], **(overrides or {})}, (REPO / cfg["data"]).resolve()
    run([sys.executable, "-m", "services.synth.local",
         "--mocap", *with_data(s["mocap"], data), "--images", *with_data(s["images"], data),
         "--exclude-ids", str(REPO / s["exclude_ids"]), "--num-poses", str(s["num_poses"]),
         "--views-per-pose", str(s["views_per_pose"]), "--seed", str(s["seed"]),
         "--shard-size", str(s["shard_size"]), "--workers", str(s["workers"]), "--out", str(out or root / "shards")])


def fit(cfg: dict, root: Path, run_dir: Path | None = None, overrides: dict | None = None) -> None:
    """A run of config ``fit`` (plus ``overrides``) on ROOT/shards in ``run_dir`` (default ROOT/train),
    or its resumption where ``run_dir`` holds a checkpoint: SystemExit, naming them, when the run was
    started with settings other than these (the config changed since; the run is left as it is)."""
    run_dir = run_dir or root / "train"
    options = {"shards": [root / "shards"], **cfg["fit"], **(overrides or {})}
    cmd = [sys.executable, "-m", "services.train", "fit"]
    if (run_dir / RUN_FILES[0]).exists():
        refuse_changed_settings(run_dir, options)
        cmd += ["--resume", "--run-dir", str(run_dir)]
    else:
        cmd += ["--run-dir", str(run_dir)]
        for key, value in options.items():
            cmd += ["--" + key.replace("_", "-"), *map(str, value if isinstance(value, list) else [value])]
    run(cmd)


def refuse_changed_settings(run_dir: Path, options: dict) -> None:
    """SystemExit when the run in ``run_dir`` was started with settings other than ``options``: resumed
    as it is, it would finish under its old settings while its card named the config of today."""
    from services.train.fit import load_checkpoint, settings_changes

    changed = settings_changes(load_checkpoint(run_dir)["settings"], options)
    if changed:
        what = "; ".join(f"{k}: {old!r} in the run, {new!r} now" for k, (old, new) in changed.items())
        raise SystemExit(f"error: {run_dir} was started with other settings than the config gives ({what}). "
                         "Put the config back to finish it, or move the folder aside to start it again.")


def lift(cfg: dict, root: Path, base: Path | None = None, classes: Path | None = None,
         fix_sides_px: float | None = None) -> None:
    """The pool photos labelled with the classes of ``classes`` (default BASE/train), in BASE/lifted
    (BASE: default ROOT); with ``fix_sides_px``, their sides corrected by models/default's answers."""
    base, data = base or root, (REPO / cfg["data"]).resolve()
    fix = ["--fix-sides", str(MODEL_DIR), "--fix-sides-px", str(fix_sides_px)] if fix_sides_px else []
    run([sys.executable, "-m", "services.train", "lift", "--images", *with_data(cfg["synthesis"]["images"], data),
         "--classes", str(classes or base / "train"), "--exclude-ids", str(REPO / cfg["synthesis"]["exclude_ids"]),
         "--shard-size", str(cfg["lift"]["shard_size"]), *fix, "--out", str(base / "lifted")])


def finetune(cfg: dict, root: Path, base: Path | None = None, overrides: dict | None = None) -> None:
    """BASE/train trained further on BASE/lifted and the first few synthetic shards, in BASE/finetune."""
    base, f = base or root, dict(cfg["finetune"])
    synthetic = sorted((root / "shards").glob("shard-*.tar"))[:f.pop("synthetic_shards")]
    fit(cfg, root, base / "finetune",
        {**f, **(overrides or {}), "init_from": base / "train", "shards": [base / "lifted", *synthetic]})


def eval_real(cfg: dict, model: Path, out: Path, *options: str) -> None:
    """``model`` (a model folder) on the held-out real photos, results in ``out``."""
    run([sys.executable, "-m", "services.train", "eval", "--model", str(model), *options,
         "--lsp", str((REPO / cfg["data"]).resolve() / "lspet"),
         "--include-ids", str(REPO / cfg["synthesis"]["exclude_ids"]), "--out", str(out)])


def regressor(cfg: dict, root: Path) -> None:
    """The holistic regressor baseline: same data and backbone, fit, export and evaluated on real photos."""
    fit(cfg, root, root / "train_regressor", cfg["regressor"])
    model = root / "model_regressor"
    run([sys.executable, "-m", "services.train", "export", "--checkpoint", str(root / "train_regressor"),
         "--out", str(model)])
    eval_real(cfg, model, root / "eval_regressor.json")


REPRODUCE = ["python -m scripts.make_sample_data  # the 500 held-out validation ids",
             "python -m recipes.default.recipe all  # synth, fit, lift, finetune, eval, export (each step resumable)"]
#: The card's ``reproduce`` line of each ``extend`` round starts with this.
EXTEND_COMMAND = "python -m recipes.default.recipe extend"
REEXPORT_COMMAND = "python -m recipes.default.recipe reexport"
#: The runs that ``eval`` measures: the synthetic-only run and its fine-tuned successor.
RUNS = ("train", "finetune")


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


def export(cfg: dict, checkpoint: Path, out: Path, model_id: str, metrics: Path | None = None,
           refine: bool = True, weights: bool = False) -> None:
    """Export the run ``checkpoint`` to ``out`` (with the test-time flip when config ``flip_test`` says so,
    and the network's view of the crop's centre enlarged by config ``test_zoom``, default 1: none);
    ``refine=False``: a hybrid run's class means alone (id suffix -class-means); ``weights``: also
    weights.pt, the start for fine-tuning."""
    model_id += "" if refine else "-class-means"
    zoom = cfg.get("test_zoom", 1.0)
    run([sys.executable, "-m", "services.train", "export", "--checkpoint", str(checkpoint),
         "--out", str(out), "--model-id", model_id, *(["--metrics", str(metrics)] if metrics else []),
         *([] if refine else ["--no-refine"]), *(["--flip-test"] if cfg.get("flip_test") else []),
         *(["--zoom", str(zoom)] if zoom != 1.0 else []), *(["--weights"] if weights else [])])


def export_run(cfg: dict, root: Path, out: Path, run_name: str, refine: bool = True, weights: bool = False) -> None:
    """One of the recipe's RUNS to ``out``, its card carrying the run's metrics (``card_metrics``) and the
    commands that reproduce it (``REPRODUCE``; a sweep candidate's card does not: ``all`` does not make it)."""
    export(cfg, root / run_name, out, cfg["model_ids"][run_name], card_metrics(root, run_name), refine, weights)
    set_reproduce(out, REPRODUCE)


def repo_commit() -> str:
    """The checked-out commit (short), with ``+changes`` when tracked files differ from it: what a step ran.

    models/default is left out of the comparison: it is ``extend``'s input, named in the card by its
    version, and rounds run back to back replace it before it is committed.
    """
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()

    try:
        sha = git("rev-parse", "--short=12", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", ".", f":!{MODEL_PATH}")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return sha + ("+changes" if dirty else "")


def set_reproduce(model: Path, commands: list[str]) -> None:
    """The card of ``model`` names the commands that reproduce it, beside the training command it records."""
    card_path = model / CARD_NAME
    card = json.loads(card_path.read_text())
    card["training"]["reproduce"] = commands
    card_path.write_text(json.dumps(card, indent=2, sort_keys=True) + "\n")


def evaluate(cfg: dict, root: Path) -> None:
    for run_name in RUNS:
        if not (root / run_name / "checkpoint.pt").exists():
            continue
        # Export to a scratch folder first: what ships (the ONNX graph) is what is measured.
        scratch = root / f"model_{run_name}"
        export_run(cfg, root, scratch, run_name)
        # The held-out real photos (what the model card reports), with the training mean pose beside them.
        eval_real(cfg, scratch, root / f"eval_{run_name}.json", "--baseline", "--baseline-shards", str(root / "shards"))
        if cfg["fit"]["head"] == "hybrid":
            # The same network answering with its class means alone: what the 2D branch adds.
            export_run(cfg, root, root / f"model_{run_name}_classes", run_name, refine=False)
            eval_real(cfg, root / f"model_{run_name}_classes", root / f"eval_{run_name}_classes.json")
        # The synthetic validation split (MoCap poses held out of training), for comparison.
        run([sys.executable, "-m", "services.train", "eval", "--model", str(scratch),
             "--shards", str(root / "shards"), "--split", "val",
             "--out", str(root / f"eval_{run_name}_synthetic.json")])


def short_budget(steps: int) -> dict:
    """fit overrides for a sweep run of ``steps`` steps: the whole cosine schedule, 10 % warm-up, one validation."""
    return {"max_steps": steps, "decay_steps": steps, "warmup_steps": max(1, steps // 10), "eval_every": steps,
            "checkpoint_every": max(1, steps // 2)}


def real_errors(path: Path, key: str | None = None) -> dict[str, float]:
    """{"top1", "oracle"}: the 13-joint 2D errors (px) of model ``key`` in the eval results ``path`` (None:
    of the one model there)."""
    results = json.loads(path.read_text())["results"]
    (result,) = results.values() if key is None else [results[key]]
    return {which: groups["all"] for which, groups in result["pose_2d_px"].items()}


def sweep(cfg: dict, root: Path) -> list[dict]:
    """K and the architecture, chosen on the held-out real photos (config ``sweep``).

    Each candidate (arch, K) goes through both stages, ``fit`` then ``lift`` and ``finetune``, at a short
    budget of steps (a candidate may set its own: the same wall-clock for a slower network), in
    ROOT/sweep/NAME, and is exported as the recipe ships it and evaluated on the held-out photos, with its
    class means alone beside it. Resumable like the steps it is made of (a finished evaluation is kept).
    Writes ROOT/sweep/summary.json and returns its rows, the lowest top-1 error first.
    """
    s = cfg["sweep"]
    rows = []
    for cand in s["candidates"]:
        base = root / "sweep" / cand["name"]
        model = {"arch": cand["arch"], "num_classes": cand["num_classes"]}
        steps = (cand.get("fit_steps", s["fit_steps"]), cand.get("finetune_steps", s["finetune_steps"]))
        fit(cfg, root, base / "train", {**model, **short_budget(steps[0])})
        lift(cfg, root, base)
        finetune(cfg, root, base, {**model, **short_budget(steps[1])})
        for refine, name in ((True, "eval.json"), (False, "eval_classes.json")):
            if not (base / name).exists():
                folder = base / ("model" if refine else "model_classes")
                export(cfg, base / "finetune", folder, f"sweep-{cand['name']}", refine=refine)
                eval_real(cfg, folder, base / name)
        shipped, classes = real_errors(base / "eval.json"), real_errors(base / "eval_classes.json")
        rows.append({**cand, "fit_steps": steps[0], "finetune_steps": steps[1], "top1_px": shipped["top1"],
                     "class_means_top1_px": classes["top1"], "class_means_best_of_k_px": classes["oracle"]})
    rows.sort(key=lambda r: r["top1_px"])
    (root / "sweep" / "summary.json").write_text(json.dumps(rows, indent=1) + "\n")
    print("candidate | steps (fit + finetune) | top-1 px | class means top-1 px | class means best-of-k px")
    for r in rows:
        print(f"{r['name']} | {r['fit_steps']} + {r['finetune_steps']} | {r['top1_px']:.1f} | "
              f"{r['class_means_top1_px']:.1f} | {r['class_means_best_of_k_px']:.1f}")
    return rows


def extend_base(root: Path, version: str, attempt: int = 1) -> Path:
    """The folder of an ``extend`` round from model ``version``: ROOT/extend-VERSION, -aN for attempt N > 1."""
    return root / (f"extend-{version}" + (f"-a{attempt}" if attempt > 1 else ""))


def extend(cfg: dict, root: Path, attempt: int = 1) -> dict:
    """The shipped model trained further, shipped in its place when it does better on the held-out photos.

    Stage 2 flattens but has not converged, and one session's compute may not afford the whole recipe
    again: this step starts from models/default/weights.pt instead. In ROOT/extend-VERSION (VERSION: the
    starting model's): a small synthetic set of its own (config ``extend.synthesis``: overrides of
    ``synthesis``, a new seed, plus one per earlier round: new images each round), the pool photos
    lifted with the model's own classes, and a run of ``finetune``'s settings with the other ``extend``
    fields over them (its ``seed`` plus one per earlier round too: augmentation is drawn from (seed, epoch,
    sample id) and the lifted photos keep their ids, so one seed would replay the same augmented copies
    every round; a new warm-up and cosine decay; ``context_blocks``, ``backbone_blocks``,
    ``global_context`` and ``refine_blocks`` grow the network a context path, residual blocks, the 2D
    branch's view of the embedding and its refinement stage the first time they appear, and more
    residual blocks when raised; ``fix_sides_px``: the lift swaps the
    legs' or arms' sides of the pool annotations that the starting model's answers find swapped by over that
    many px, ``services.train.lift``).
    With ``average_with_start`` the round's outcome is the mean of the run's weights and the starting
    model's (``services.train.average``; the run alone is measured too, in eval-run.json), else the run;
    a round that grows the network is not averaged (its start lacks the new parts).
    The outcome is exported with its weights and measured on the held-out photos with the mean pose beside
    it; it replaces models/default when its 13-joint top-1 error is below the shipped card's by more than
    ``min_gain_px`` (default 0: any gain; a shipped model adds its megabytes to the repository), and its
    card's ``reproduce`` is the old one plus this step, at the commit it ran (the config of the next round
    may differ). Resumable like the steps it is made of. A round is deterministic (its seeds follow from the
    count of earlier rounds): ``attempt`` N > 1 runs it again in extend-VERSION-aN with both seeds moved by
    (N - 1) x ATTEMPT_SEED_STRIDE, and the card's ``reproduce`` then names the attempt.
    Returns {"from", "to"} (px) and "shipped", and with ``average_with_start`` "run_alone" (px).
    """
    card = json.loads((MODEL_DIR / CARD_NAME).read_text())
    weights, key = MODEL_DIR / WEIGHTS_NAME, f"lsp:lspet/onnx:{card['id']}"
    base = extend_base(root, card["version"], attempt)
    more, commit = dict(cfg["extend"]), repo_commit()  # the config and code this round runs
    rounds = sum(c.startswith(EXTEND_COMMAND) for c in card["training"]["reproduce"])  # before this one
    offset = rounds + (attempt - 1) * ATTEMPT_SEED_STRIDE
    images = more.pop("synthesis")
    synth(cfg, root, base / "shards", {**images, "seed": images["seed"] + offset})
    lift(cfg, root, base, classes=weights, fix_sides_px=more.pop("fix_sides_px", None))
    min_gain, average = more.pop("min_gain_px", 0.0), more.pop("average_with_start", False)
    carried = CARRY_DIR / base.name
    if carried.is_dir() and not (base / "finetune" / RUN_FILES[0]).exists():
        unpark(carried, base)
    tune = {k: v for k, v in cfg["finetune"].items() if k != "synthetic_shards"}
    options = {**tune, **more, "seed": more["seed"] + offset, "init_from": weights, "shards": extend_data(base)}
    grown = grown_parts(weights, options)
    if average and grown:  # the start has no such parts to average with: the outcome is the run alone
        print(f"extend: the run grows {grown} onto its start; its outcome is the run alone, not averaged")
        average = False
    fit(cfg, root, base / "finetune", options)
    outcome = base / AVERAGED_NAME if average else base / "finetune"  # what the round may ship
    if not evaluates_last_checkpoint(base, average):
        if average:  # the run alone is measured too: what the average adds to it
            run([sys.executable, "-m", "services.train", "average", "--checkpoints", str(base / "finetune"),
                 str(weights), "--out", str(outcome)])
            export(cfg, base / "finetune", base / "model-run", card["id"])
            eval_real(cfg, base / "model-run", base / "eval-run.json")
        export(cfg, outcome, base / "model", card["id"], weights=True)
        eval_real(cfg, base / "model", base / "eval.json", "--baseline")  # the mean pose: from weights.pt
    if carried.is_dir():  # the round is done: what was carried goes, to be committed with the outcome
        shutil.rmtree(carried)
        print(f"extend: the round is done; removed {carried}")
    before, after = card["metrics"][key]["pose_2d_px"]["top1"]["all"], real_errors(base / "eval.json", key)["top1"]
    shipped = after < before - min_gain
    if shipped:
        ship(cfg, outcome, base / "eval.json", card, EXTEND_COMMAND + (f" --attempt {attempt}" if attempt > 1 else ""),
             commit)
    alone = {"run_alone": real_errors(base / "eval-run.json")["top1"]} if average else {}
    print(f"extend: held-out top-1 {before:.2f} -> {after:.2f} px"
          + (f" (averaged with the start; the run alone: {alone['run_alone']:.2f} px); " if average else "; ")
          + ("shipped to models/default" if shipped else f"not shipped (not better by over {min_gain} px)"))
    return {"from": before, "to": after, "shipped": shipped, **alone}


def ship(cfg: dict, checkpoint: Path, evaluation: Path, card: dict, command: str, commit: str) -> None:
    """Export ``checkpoint`` to models/default with its weights and the metrics of ``evaluation``, its card's
    ``reproduce`` the shipped ``card``'s plus ``command`` (the step that made it, at ``commit``)."""
    export(cfg, checkpoint, MODEL_DIR, card["id"], evaluation, weights=True)
    set_reproduce(MODEL_DIR, [*card["training"]["reproduce"],
                              f"{command}  # from version {card['version']}, at commit {commit}"])


def reexport(cfg: dict, root: Path) -> dict:
    """The shipped weights exported again under the config's serving options, in place of the old graph.

    What a graph adds to its weights at serving time (config ``flip_test``, ``test_zoom``: the answer
    stage of ``services.train.models.ExportGraph``) may change while the weights stay: this exports
    models/default/weights.pt as the config now says into ROOT/reexport-VERSION/model (VERSION: the old
    graph's), measures it on the held-out photos with the mean pose beside it (eval.json), and ships it to
    models/default with those metrics, its card's ``reproduce`` the old one plus this step at the commit it
    ran. It ships whatever the figure (the previous graph stays in the repository's history), so that the
    next ``extend`` round compares its outcome with the shipped weights as the config serves them.
    Returns {"from", "to"} (px, the 13-joint top-1 error of the old card and of the new graph).
    """
    card = json.loads((MODEL_DIR / CARD_NAME).read_text())
    weights, key, commit = MODEL_DIR / WEIGHTS_NAME, f"lsp:lspet/onnx:{card['id']}", repo_commit()
    base = root / f"reexport-{card['version']}"
    export(cfg, weights, base / "model", card["id"], weights=True)
    eval_real(cfg, base / "model", base / "eval.json", "--baseline")  # the mean pose: from its weights.pt
    ship(cfg, weights, base / "eval.json", card, REEXPORT_COMMAND, commit)
    before, after = card["metrics"][key]["pose_2d_px"]["top1"]["all"], real_errors(base / "eval.json", key)["top1"]
    print(f"reexport: held-out top-1 {before:.2f} -> {after:.2f} px; shipped to models/default")
    return {"from": before, "to": after}


def grown_parts(start: Path, options: dict) -> list[str]:
    """The growable parts (``services.train.models.GROWABLE``) that a run of ``options`` from the checkpoint
    ``start`` makes larger than the start has them."""
    from services.train.fit import checkpoint_parts, load_checkpoint

    return [part for part, have in checkpoint_parts(load_checkpoint(start)).items() if options.get(part, 0) > have]


def evaluates_last_checkpoint(base: Path, averaged: bool = False) -> bool:
    """Whether BASE/eval.json is the evaluation of the round's outcome as it stands: written after the
    checkpoint of the run in BASE/finetune (a run trained again, or anew, since makes it stale), of a model
    (BASE/model) that is averaged with the round's start when ``averaged`` says so and only then (a round
    measured before config ``average_with_start`` changed is stale too)."""
    evaluation, checkpoint, card = base / "eval.json", base / "finetune" / RUN_FILES[0], base / "model" / CARD_NAME
    if not (evaluation.exists() and card.exists()):
        return False
    if ("averaged_with" in json.loads(card.read_text())["training"]) != averaged:
        return False
    return not checkpoint.exists() or evaluation.stat().st_mtime_ns > checkpoint.stat().st_mtime_ns


def extend_data(base: Path) -> list[Path]:
    """The shard folders an ``extend`` round in BASE trains on: the lifted pool photos, its synthetic set."""
    return [base / "lifted", base / "shards"]


def shard_hashes(folders: list[Path]) -> dict[str, list[str]]:
    """{folder name: the sha256 of each of its shards, in order}."""
    return {f.name: [sha256_file(s) for s in list_shards(f)] for f in folders}


def park(cfg: dict, root: Path, attempt: int = 1) -> Path:
    """The shipped model's unfinished ``extend`` round kept in the repository, for ``extend`` elsewhere.

    A round may need more time than one session has, and ROOT does not travel with a checkout: this
    copies its run's last checkpoint (at the step it is on: SIGTERM to the round's ``fit`` writes one and
    stops it), the log up to that step and the classes to CARRY_DIR/extend-VERSION/, with ``carry.json``
    (the step, and the sha256 of every shard the run trains on). ``extend`` in a checkout holding it makes
    the same data again (synthesis and lift are deterministic), puts the run back and continues it; when
    the round is done it removes the folder. About 45 MB for the default model (weights and AdamW state).
    ``attempt``: the round's, as for ``extend``. Returns the folder; DataSourceError when the round has no
    checkpoint.
    """
    from services.train.fit import load_checkpoint, log_until, save_atomic

    base = extend_base(root, json.loads((MODEL_DIR / CARD_NAME).read_text())["version"], attempt)
    run_dir, out = base / "finetune", CARRY_DIR / base.name
    ckpt = load_checkpoint(run_dir)  # one read: a fit still running may replace the file meanwhile
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_atomic(ckpt, tmp / RUN_FILES[0])
    (tmp / RUN_FILES[1]).write_text(log_until(run_dir / RUN_FILES[1], ckpt["step"]))
    shutil.copyfile(run_dir / RUN_FILES[2], tmp / RUN_FILES[2])
    carry = {"step": ckpt["step"], "max_steps": ckpt["settings"]["max_steps"], "commit": repo_commit(),
             "shards": shard_hashes(extend_data(base))}
    (tmp / "carry.json").write_text(json.dumps(carry, indent=1) + "\n")
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    print(f"park: step {ckpt['step']} of {carry['max_steps']} kept in {out}; commit it, and "
          "`extend` in the next checkout continues from there")
    return out


def unpark(carried: Path, base: Path) -> None:
    """Put a ``park``ed round back as BASE/finetune, its paths made BASE's; the data made again are
    checked against the ones it trained on (a difference, from another machine's image codecs say, is
    reported: the run goes on with them, the same images but for rounding)."""
    from services.train.fit import load_checkpoint, save_atomic

    carry = json.loads((carried / "carry.json").read_text())
    data = extend_data(base)
    changed = [name for name, hashes in shard_hashes(data).items() if hashes != carry["shards"].get(name)]
    ckpt = load_checkpoint(carried / RUN_FILES[0])
    run_dir = base / "finetune"
    ckpt["settings"] = {**ckpt["settings"], "run_dir": str(run_dir), "shards": [str(d) for d in data],
                        "init_from": str(MODEL_DIR / WEIGHTS_NAME)}  # the round's start, in this checkout
    run_dir.mkdir(parents=True, exist_ok=True)
    for name in RUN_FILES[1:]:
        shutil.copyfile(carried / name, run_dir / name)
    save_atomic(ckpt, run_dir / RUN_FILES[0])  # last: its presence marks the run as put back
    print(f"extend: continuing the round from step {carry['step']} (carried in {carried})"
          + (f"; note: the shards of {changed} differ from the ones it trained on" if changed else ""))


STEPS = ("synth", "fit", "lift", "finetune", "eval", "export", "heldout3d", "regressor")
#: Steps that ``all`` leaves out.
EXTRA_STEPS = ("sweep", "extend", "park", "reexport")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("step", nargs="?", default="all", choices=(*STEPS, *EXTRA_STEPS, "all"))
    parser.add_argument("--root", type=Path, default=REPO / "var" / "recipes" / "default")
    parser.add_argument("--attempt", type=int, default=1,
                        help="extend and park: run the round again with other seeds (N >= 1; 1 is the round itself)")
    args = parser.parse_args(argv)
    if args.attempt < 1 or (args.attempt > 1 and args.step not in ("extend", "park")):
        parser.error("--attempt is a number from 1, for extend and park only")
    cfg = json.loads(CONFIG.read_text())
    root = args.root.resolve()
    for step in STEPS if args.step == "all" else (args.step,):
        if step == "export":
            export_run(cfg, root, MODEL_DIR, cfg["ship"], weights=True)
        elif step in ("extend", "park"):
            {"extend": extend, "park": park}[step](cfg, root, args.attempt)
        else:
            {"synth": synth, "fit": fit, "lift": lift, "finetune": finetune, "eval": evaluate,
             "regressor": regressor, "sweep": sweep, "reexport": reexport, "heldout3d": heldout3d}[step](cfg, root)


if __name__ == "__main__":
    main()
