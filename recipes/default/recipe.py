"""The default model's recipe: synthesise, fit, evaluate on held-out real photos, export.

    python -m recipes.default.recipe [synth|fit|lift|finetune|eval|export|heldout3d|regressor|all|sweep|extend|reexport]
        [--root DIR] [--data DIR] [--config FILE] [--model-dir DIR] [--reseed N]

Steps (``recipes.default.pipeline`` and ``recipes.default.extend``):
- ``synth``: the synthetic training set (paper section 3), shards in ROOT/shards.
- ``fit``: the model on the synthetic images alone (config ``fit``), run ROOT/train.
- ``lift``: the real pool photos labelled with the best-fitting class of ``fit``, in ROOT/lifted.
- ``finetune``: ``fit``'s model trained further on the lifted photos mixed with some synthetic shards
  (config ``finetune``), run ROOT/finetune.
- ``eval``: each of the two runs, exported as it ships, on the held-out real photos and on the synthetic
  validation split.
- ``export``: the run named by config ``ship`` to models/default/, with its torch weights (weights.pt:
  ``fit --init-from models/default/weights.pt`` fine-tunes the default model on other data).
- ``heldout3d``: the shipped model's 3D answers on a MoCap subject and photos that training never saw
  (``recipes.default.heldout3d``), with the fixed-pose baselines, in ROOT/eval_heldout3d.json.
- ``regressor``: the holistic regressor baseline (synthetic images alone).
- ``sweep`` (not part of ``all``; after ``synth``): K and the architecture compared on the held-out photos.
- ``extend`` (not part of ``all``): the shipped model trained further from its weights.pt (config
  ``extend``), shipped when it beats the shipped card on the held-out photos. The step is deterministic
  (its seeds follow from the count of earlier ``extend`` steps in the card); ``--reseed N`` runs it with
  its seeds moved by N x 1000.
- ``reexport`` (not part of ``all``): the shipped weights exported again as the config now serves them.

Every step is resumable: run it again over the same ROOT (``--root``, default ``$RECIPE_ROOT``, else
var/recipes/default in the repository) and it goes on from what is there; a fit stopped by SIGTERM
writes its checkpoint and continues from it. The config's sources are relative to DATA (``--data``,
default ``$MOCAP_DATA``, else config ``data`` relative to the repository); ``--config`` names other
settings than config.json, ``--model-dir`` another folder to ship to than models/default.

The 500 validation images (recipes/default/val_ids.json, made by scripts/make_sample_data.py) are kept
out of the synthesis pool and out of the lifted photos; both steps fail if any of them gets in, and
``eval`` measures the models on exactly those real photos, cropped with the normalisation box
(docs/design.md).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from pydantic import ValidationError

from shared.errors import PoseError

from recipes.default.context import load_recipe, name_root_in_cards
from recipes.default.extend import extend_step, reexport_step
from recipes.default.heldout3d import heldout3d_step
from recipes.default.pipeline import (eval_step, export_step, finetune_step, fit_step, lift_step, regressor_step,
                                      sweep_step, synth_step)

#: The steps of ``all``, in order.
STEPS = {"synth": synth_step, "fit": fit_step, "lift": lift_step, "finetune": finetune_step, "eval": eval_step,
         "export": export_step, "heldout3d": heldout3d_step, "regressor": regressor_step}
#: Steps that ``all`` leaves out.
EXTRA_STEPS = {"sweep": sweep_step, "reexport": reexport_step}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m recipes.default.recipe", description=__doc__.splitlines()[0])
    parser.add_argument("step", nargs="?", default="all", choices=(*STEPS, *EXTRA_STEPS, "extend", "all"))
    parser.add_argument("--root", type=Path, default=None,
                        help="the working folder (default $RECIPE_ROOT, else var/recipes/default)")
    parser.add_argument("--data", type=Path, default=None,
                        help="the folder the config's sources are relative to (default $MOCAP_DATA, else config data)")
    parser.add_argument("--config", type=Path, default=None,
                        help="the recipe's settings (default recipes/default/config.json)")
    parser.add_argument("--model-dir", type=Path, default=None,
                        help="where export, extend and reexport ship the model (default models/default)")
    parser.add_argument("--reseed", type=int, default=0,
                        help="extend: run the step with its seeds moved by N x 1000 (N >= 0)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the named step (or ``all``); domain errors end it with a one-line message and exit status 2."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.reseed < 0 or (args.reseed and args.step != "extend"):
        parser.error("--reseed is a number from 0, for extend only")
    cfg = json.loads(args.config.read_text()) if args.config else None
    recipe = load_recipe(args.root, args.data, args.model_dir, cfg)
    name_root_in_cards(recipe.root)
    try:
        if args.step == "extend":
            extend_step(recipe, args.reseed)
        else:
            for name in STEPS if args.step == "all" else (args.step,):
                {**STEPS, **EXTRA_STEPS}[name](recipe)
    except (PoseError, ValidationError) as e:  # bad data or bad settings: a message, not a traceback
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
