"""Build the model card (``model.json``) of an exported checkpoint.

The fields and their meaning are the contract in ``shared.modelcard``, which
also validates a card against its graph (and is what infer reads).

A card names no folder of the machine it was made on (``portable``): paths under
the repository are written relative to it, and paths under the folder of the
environment variable ``RECIPE_ROOT``, when it is set (a recipe's working root,
``recipes.default.context``), as ``$RECIPE_ROOT/...``, so that its commands run
as written from the repository (with ``RECIPE_ROOT`` exported).
"""

from __future__ import annotations

import datetime as dt
import os
import re
from pathlib import Path

from shared.camera import CROP_SIZE
from shared.modelcard import INPUT_NAME, INPUT_SHAPE, OUTPUT_NAMES, UNITS, expected_top_k
from shared.shards import sha256_file
from shared.skeleton import JOINTS
from services.train.models import IMAGE_MEAN, IMAGE_STD, POSE_3D_RANGE_M


#: The repository: paths under it are written relative to it.
REPO = Path(__file__).resolve().parents[2]
#: The environment variable that names a recipe's working root (written as ``$RECIPE_ROOT``).
ROOT_VARIABLE = "RECIPE_ROOT"


def path_names() -> dict[str, str]:
    """{absolute folder: how a card writes it}, the longest first: ``$RECIPE_ROOT``'s folder when the
    variable is set, and the repository as "" (relative)."""
    names = {str(REPO): ""}
    if os.environ.get(ROOT_VARIABLE):
        names[str(Path(os.environ[ROOT_VARIABLE]).resolve())] = "$" + ROOT_VARIABLE
    return dict(sorted(names.items(), key=lambda item: -len(item[0])))


def portable(value: object, names: dict[str, str]) -> object:
    """``value`` (JSON: dicts, lists, strings, numbers) with each absolute folder of ``names`` written as
    its name: ``/repo/var/x`` -> ``var/x`` for {"/repo": ""}, ``/data/run/x`` -> ``$RECIPE_ROOT/x`` for
    {"/data/run": "$RECIPE_ROOT"}; a folder on its own becomes its name, or "." for "". Only whole path
    components match (``/repo2`` is not under ``/repo``)."""
    if isinstance(value, dict):
        return {k: portable(v, names) for k, v in value.items()}
    if isinstance(value, list):
        return [portable(v, names) for v in value]
    if not isinstance(value, str):
        return value
    for folder, name in names.items():
        start = r"(?<![^\s'\"=:])" + re.escape(folder)  # at the start of a word, an option's value or a source
        value = re.sub(start + "/", name + "/" if name else "", value)
        value = re.sub(start + r"(?=$|[\s'\"])", name or ".", value)
    return value


def build_card(ckpt: dict, onnx_path: Path, metrics: dict | None = None,
               model_id: str | None = None, created: dt.datetime | None = None, refine: bool = True,
               flip: bool = False, zoom: float = 1.0) -> dict:
    """The card of ``onnx_path``, exported from the checkpoint dict ``ckpt``, its paths ``portable``.

    T (``top_k``) is the contract's: min(50, K), or 1 for the regressor.
    ``metrics`` defaults to the checkpoint's last validation. ``refine``:
    whether a hybrid graph serves its 2D branch; ``flip``: whether the graph
    averages over the mirrored image too; ``zoom``: how many times the graph
    enlarges the crop's centre for the network (all ``models.ExportGraph``).
    The version is the first 12 hex digits of the ONNX file's sha256, so two
    different graphs never share one.
    """
    sha = sha256_file(onnx_path)
    head, k = ckpt["head"], int(ckpt["num_classes"])
    created = created or dt.datetime.now(dt.timezone.utc)
    card = {
        "id": model_id or f"pose-{ckpt['arch']}-{head}-k{k}",
        "version": sha[:12],
        "created": created.isoformat(timespec="seconds"),
        "architecture": ckpt["arch"],
        "head": head,
        "num_classes": k,
        "top_k": expected_top_k(head, k),
        "input": {"name": INPUT_NAME, "shape": list(INPUT_SHAPE), "color": "RGB", "range": [0, 255],
                  "size": [CROP_SIZE, CROP_SIZE], "mean": list(IMAGE_MEAN), "std": list(IMAGE_STD)},
        "joints": list(JOINTS),
        "outputs": list(OUTPUT_NAMES),
        "units": dict(UNITS),
        "training": {
            "manifests": ckpt.get("manifests", []),
            "command": ckpt["commands"][0],
            "resume_commands": ckpt["commands"][1:],
            "steps": int(ckpt["step"]),
            "seed": int(ckpt["seed"]),
            "settings": ckpt.get("settings", {}),
            "class_counts": {"min": int(min(ckpt["classes"]["counts"])), "max": int(max(ckpt["classes"]["counts"]))}
            if ckpt.get("classes") is not None else None,
            "init_from": ckpt.get("init_from"),  # the run a fine-tuned model started from, with its commands
        },
        "metrics": metrics if metrics is not None else {"validation": ckpt.get("val", {})},
        "onnx_sha256": sha,
        "test_time_flip": flip,
        "test_time_zoom": zoom,
    }
    if ckpt.get("averaged_with"):  # average.average_checkpoints: the other runs in the weights
        card["training"]["averaged_with"] = ckpt["averaged_with"]
    if head == "hybrid":
        card["answer"] = {
            "pose_2d": "the 2D joint branch, the same for every hypothesis" if refine else "the class mean",
            "pose_3d": ("the class mean moved across the image plane onto pose_2d at the class's "
                        "weak-perspective scale; depths from the class") if refine else "the class mean"}
    if head == "regressor":
        card["regression"] = {"pose_3d": f"metres / {POSE_3D_RANGE_M}", "pose_2d": f"(u / {CROP_SIZE}) * 2 - 1"}
    return portable(card, path_names())
