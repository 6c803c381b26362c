"""The recipe's held-out-subject 3D step: rebuild the shard, prove it is held out, measure the model on it.

    python -m recipes.default.recipe heldout3d [--root DIR] [--model-dir DIR]

Config ``heldout3d``: the subject (``FORMAT:REL`` under the recipe's DATA, e.g.
``h36m:h36m/S9.npz``), and the shard's ``num_poses``, ``seed`` and
``shard_size``. The step
1. rebuilds the shard in ROOT/heldout3d (``services.synth.heldout``: the
   subject's poses under the 5 cm rule, one random view each, pasted from the
   held-out photos of config ``synthesis.exclude_ids`` only); the shard is
   deterministic, so a complete one is kept;
2. proves that neither the subject's poses nor the shard's photos are in
   training (``services.train.heldout.check_held_out``): no training MoCap
   source of config ``synthesis.mocap`` is the subject or holds it, and no
   sample of the training shards in ROOT (``shards``, ``lifted``, where they
   exist) shows the subject or uses one of the shard's photos;
3. measures the model (default models/default) and the two fixed poses on it
   (``services.train eval --heldout-3d``), the upright one from the training
   MoCap, and writes ROOT/eval_heldout3d.json; prints the table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from recipes.default.context import Recipe
from services.synth.heldout import build_heldout_shard
from services.train.heldout import check_held_out, read_heldout_labels, run_heldout_eval
from shared.errors import InvalidInputError
from shared.sources import read_id_list

#: The training data folders under ROOT that the leak check reads.
TRAINING_FOLDERS = ("shards", "lifted")


def build_shard(recipe: Recipe) -> Path:
    """Step 1: the held-out shard in ROOT/heldout3d (kept when complete)."""
    h, s = recipe.cfg["heldout3d"], recipe.cfg["synthesis"]
    out = recipe.root / "heldout3d"
    build_heldout_shard(argparse.Namespace(
        mocap=recipe.sources([h["subject"]]), images=recipe.sources(s["images"]), include_ids=recipe.held_out_ids,
        num_poses=h["num_poses"], seed=h["seed"], shard_size=h["shard_size"], workers=1, out=out))
    return out


def check(recipe: Recipe, shard: Path) -> dict[str, int]:
    """Step 2: SystemExit naming the leak when the subject's poses or the shard's photos are in training."""
    cfg = recipe.cfg
    training = [recipe.root / name for name in TRAINING_FOLDERS if (recipe.root / name).is_dir()]
    try:
        counts = check_held_out(read_heldout_labels(shard), recipe.sources([cfg["heldout3d"]["subject"]])[0],
                                recipe.sources(cfg["synthesis"]["mocap"]), training,
                                read_id_list(recipe.held_out_ids))
    except InvalidInputError as e:
        raise SystemExit(f"error: the held-out subject is not held out: {e}") from None
    print(f"held out: {json.dumps(counts)} (training folders checked: {[t.name for t in training]})", flush=True)
    return counts


def heldout3d_step(recipe: Recipe) -> dict:
    """The step: build, check, measure the model folder; returns the report (also in ROOT/eval_heldout3d.json)."""
    shard = build_shard(recipe)
    check(recipe, shard)
    report = run_heldout_eval(shard, model_dir=recipe.model_dir,
                              upright_mocap=recipe.sources(recipe.cfg["synthesis"]["mocap"]),
                              out=recipe.root / "eval_heldout3d.json")
    print(report["table"], flush=True)
    return report
