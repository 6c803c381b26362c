"""The recipe's held-out-subject 3D step: rebuild the shard, prove it is held out, measure the model on it.

    python -m recipes.default.heldout3d [--root DIR] [--model DIR]

Config ``heldout3d``: the subject (``FORMAT:REL`` under config ``data``, e.g.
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
import shlex
import sys
from pathlib import Path

from services.synth import heldout as synth_heldout
from services.train.heldout import check_held_out, read_heldout_labels, run_heldout_eval
from shared.errors import InvalidInputError
from services.common.cli import source_arg
from shared.sources import read_id_list

REPO = Path(__file__).resolve().parents[2]
CONFIG = Path(__file__).resolve().parent / "config.json"
MODEL_DIR = REPO / "models" / "default"
#: The training data folders under ROOT that the leak check reads.
TRAINING_FOLDERS = ("shards", "lifted")


def sources(cfg: dict, specs: list[str]) -> list[tuple[str, Path]]:
    """``FORMAT:REL`` specs of the config -> (format, path under config ``data``)."""
    data = (REPO / cfg["data"]).resolve()
    return [(fmt, data / rel) for fmt, rel in map(source_arg, specs)]


def as_args(pairs: list[tuple[str, Path]]) -> list[str]:
    return [f"{fmt}:{path}" for fmt, path in pairs]


def build_shard(cfg: dict, root: Path) -> Path:
    """Step 1: the held-out shard in ROOT/heldout3d (kept when complete)."""
    h, s = cfg["heldout3d"], cfg["synthesis"]
    argv = ["--mocap", *as_args(sources(cfg, [h["subject"]])), "--images", *as_args(sources(cfg, s["images"])),
            "--include-ids", str(REPO / s["exclude_ids"]), "--num-poses", str(h["num_poses"]),
            "--seed", str(h["seed"]), "--shard-size", str(h["shard_size"]), "--out", str(root / "heldout3d")]
    print("+", shlex.join(["python", "-m", "services.synth.heldout", *argv]), flush=True)
    if synth_heldout.main(argv):
        raise SystemExit(2)
    return root / "heldout3d"


def check(cfg: dict, root: Path, shard: Path) -> dict[str, int]:
    """Step 2: SystemExit naming the leak when the subject's poses or the shard's photos are in training."""
    training = [root / name for name in TRAINING_FOLDERS if (root / name).is_dir()]
    try:
        counts = check_held_out(read_heldout_labels(shard), sources(cfg, [cfg["heldout3d"]["subject"]])[0],
                                sources(cfg, cfg["synthesis"]["mocap"]), training,
                                read_id_list(REPO / cfg["synthesis"]["exclude_ids"]))
    except InvalidInputError as e:
        raise SystemExit(f"error: the held-out subject is not held out: {e}") from None
    print(f"held out: {json.dumps(counts)} (training folders checked: {[str(t) for t in training]})", flush=True)
    return counts


def heldout3d(cfg: dict, root: Path, model: Path = MODEL_DIR) -> dict:
    """The step: build, check, measure; returns the report (also in ROOT/eval_heldout3d.json)."""
    shard = build_shard(cfg, root)
    check(cfg, root, shard)
    upright = sources(cfg, cfg["synthesis"]["mocap"])
    out = root / "eval_heldout3d.json"
    print("+", shlex.join(["python", "-m", "services.train", "eval", "--model", str(model), "--heldout-3d",
                           str(shard), "--upright-mocap", *as_args(upright), "--heldout-3d-out", str(out)]),
          flush=True)
    report = run_heldout_eval(shard, model_dir=model, upright_mocap=upright, out=out)
    print(report["table"], flush=True)
    return report


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=REPO / "var" / "recipes" / "default")
    parser.add_argument("--model", type=Path, default=MODEL_DIR, help="the model folder to measure")
    args = parser.parse_args(argv)
    heldout3d(json.loads(CONFIG.read_text()), args.root.resolve(), args.model)


if __name__ == "__main__":
    sys.exit(main())
