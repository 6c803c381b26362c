"""Build the model card (``model.json``) of an exported checkpoint.

The fields and their meaning are the contract in ``shared.modelcard``, which
also validates a card against its graph (and is what infer reads).
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path

from shared.camera import CROP_SIZE
from shared.modelcard import INPUT_NAME, INPUT_SHAPE, OUTPUT_NAMES, UNITS, expected_top_k
from shared.shards import sha256_file
from shared.skeleton import JOINTS
from services.train.models import IMAGE_MEAN, IMAGE_STD, POSE_3D_RANGE_M


def build_card(ckpt: dict, onnx_path: Path, metrics: dict | None = None,
               model_id: str | None = None, created: dt.datetime | None = None, refine: bool = True,
               flip: bool = False, zoom: float = 1.0) -> dict:
    """The card of ``onnx_path``, exported from the checkpoint dict ``ckpt``.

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
    return card
