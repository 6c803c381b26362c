"""Faster copies of a model folder for serving: an int8 graph and a graph-optimised one.

    python -m services.train quantize --model models/default --out var/model-int8 \\
        --lsp ../shared/data/lspet --exclude-ids recipes/default/val_ids.json
    python -m services.train optimize --model models/default --out var/model-opt

``quantize_model`` writes the int8 copy: onnxruntime's static quantization
in the QDQ format (QuantizeLinear/DequantizeLinear pairs that onnxruntime
fuses into integer kernels), weights int8 per output channel, activations
uint8 per tensor, with their ranges calibrated on real person crops
(``calibration_crops``: photos of an LSP-format folder cropped as ``eval``
crops them). Only the image network's convolutions are quantized by default
(``QUANTIZED_OPS``); the nodes whose names match ``KEEP_FLOAT`` (the layers
that answer heatmap scores and class logits, where a rounding moves joints
and classes) and everything after the network (softmax, top-k, soft-argmax,
the pose geometry, a lifting network) stay float. ``optimize_model`` writes
the graph as onnxruntime rewrites it at the portable "extended" level
(fusions, constant folding; no CPU-specific layouts), so a session starts
without redoing that work.

Either copy is a whole model folder: the graph, and the source's card with
the new graph's sha256 and version, and a ``derived`` entry naming the source
version, the step and its settings. The card's ``metrics`` stay the source's
(measured on the float graph); ``answer_agreement`` measures how far the copy
answers from its source on given crops, and ``services.train eval`` measures
it on a validation set.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from services.common.onnx_model import load_model_card
from services.train.predictors import OnnxPredictor
from shared.crops import crop_pool_entries
from shared.errors import InvalidInputError
from shared.modelcard import CARD_NAME, INPUT_NAME, ONNX_NAME, OUTPUT_NAMES
from shared.shards import sha256_file, write_json_atomic
from shared.sources import load_pool, read_id_list

#: The operators that are quantized (the image network's compute: its convolutions).
QUANTIZED_OPS = ("Conv",)
#: Node-name fragments of the layers kept float: the heatmap scores (first stage, refine
#: stage's last layer, the context path's and laterals' last layers feed sums) and the class logits.
KEEP_FLOAT = ("/joints/heatmaps", "/joints/refine/refine.4", "/joints/context/context.3", "/joints/laterals",
              "/net/output", "/features.1/")
CALIBRATION_METHODS = ("minmax", "percentile", "entropy")


def calibration_crops(lsp: str | os.PathLike, count: int = 200, seed: int = 0,
                      include_ids: set[str] | None = None, exclude_ids: set[str] | None = None) -> np.ndarray:
    """``count`` person crops drawn (seeded) from an LSP-format folder, cropped as ``eval`` crops them.

    Returns (N, 3, 220, 220) float32 RGB 0..255, N <= count (entries with too
    few visible joints are skipped). ``include_ids`` / ``exclude_ids``: the
    photos to draw from, e.g. every one but the held-out validation photos.
    """

    pool = load_pool([("lsp", Path(lsp))], mirror=False, exclude_ids=exclude_ids)
    chosen = [i for i, pid in enumerate(pool.ids) if include_ids is None or pid in include_ids]
    if not chosen:
        raise InvalidInputError(f"no photo of {lsp} to calibrate on", field="lsp")
    picked = np.random.default_rng(seed).choice(chosen, min(count, len(chosen)), replace=False)
    images, _, _, _ = crop_pool_entries(pool, sorted(int(i) for i in picked))
    return images


class CropReader:
    """onnxruntime's calibration data reader over (N, 3, 220, 220) crops, ``batch`` at a time."""

    def __init__(self, crops: np.ndarray, batch: int = 1) -> None:
        self.crops = np.ascontiguousarray(crops, np.float32)
        self.batch = batch
        self._it: Iterator[np.ndarray] = iter(())
        self.rewind()

    def get_next(self) -> dict[str, np.ndarray] | None:
        x = next(self._it, None)
        return None if x is None else {INPUT_NAME: x}

    def rewind(self) -> None:
        self._it = iter(self.crops[i:i + self.batch] for i in range(0, len(self.crops), self.batch))


def float_nodes(onnx_path: str | os.PathLike, keep_float: Sequence[str]) -> list[str]:
    """The names of the graph's nodes that contain any of the ``keep_float`` fragments."""
    import onnx

    graph = onnx.load(str(onnx_path), load_external_data=False).graph
    return [n.name for n in graph.node if any(part in n.name for part in keep_float)]


def quantize_graph(src: str | os.PathLike, dst: str | os.PathLike, crops: np.ndarray, *,
                   method: str = "minmax", ops: Sequence[str] = QUANTIZED_OPS,
                   keep_float: Sequence[str] = KEEP_FLOAT, reduce_range: bool = False,
                   percentile: float = 99.999) -> dict:
    """Write the int8 QDQ copy of the ONNX graph ``src`` to ``dst``; returns the settings used.

    crops: (N, 3, 220, 220) float32 RGB 0..255, the calibration inputs.
    ``method``: how activation ranges are read from them (``CALIBRATION_METHODS``);
    ``reduce_range``: 7-bit weights (room for AVX2's 16-bit sums of products).
    """
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if method not in CALIBRATION_METHODS:
        raise ValueError(f"method {method!r} is not one of {CALIBRATION_METHODS}")
    calibrate = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile,
                 "entropy": CalibrationMethod.Entropy}[method]
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=dst.parent) as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        # Shape inference and the basic rewrites first, as onnxruntime's quantizer asks. Its symbolic
        # shape inference asserts on some reshapes of dynamic rank (a lifting network's); ONNX's own
        # shape inference then does, as the convolutions' shapes are all it needs.
        try:
            quant_pre_process(str(src), str(prepared))
        except AssertionError:
            quant_pre_process(str(src), str(prepared), skip_symbolic_shape=True)
        excluded = float_nodes(prepared, keep_float)
        extra = {"CalibPercentile": percentile} if method == "percentile" else {}
        out = dst.with_name(f"{dst.name}.tmp-{os.getpid()}")
        quantize_static(str(prepared), str(out), CropReader(crops), quant_format=QuantFormat.QDQ,
                        per_channel=True, reduce_range=reduce_range, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8, op_types_to_quantize=list(ops),
                        nodes_to_exclude=excluded, calibrate_method=calibrate, extra_options=extra)
    os.replace(out, dst)
    settings = {"format": "QDQ", "weights": "int8, per output channel", "activations": "uint8, per tensor",
                "operators": list(ops), "kept_float": [k.lstrip("/") for k in keep_float],  # node name prefixes
                "calibration_method": method,
                "reduce_range": reduce_range, "calibration_crops": int(len(crops))}
    if method == "percentile":
        settings["percentile"] = percentile
    return settings


def _write_copy(model_dir: Path, out_dir: Path, graph: Path, step: str, settings: dict) -> dict:
    """Move ``graph`` into ``out_dir`` beside the source's card, re-stamped; returns the validated card."""
    card = json.loads((model_dir / CARD_NAME).read_text())
    os.replace(graph, out_dir / ONNX_NAME)
    sha = sha256_file(out_dir / ONNX_NAME)
    card["derived"] = {"from_version": card["version"], "from_onnx_sha256": card["onnx_sha256"], "step": step,
                       "settings": settings,
                       "metrics": "the card's metrics were measured on the source graph (from_version)"}
    card["onnx_sha256"], card["version"] = sha, sha[:12]
    write_json_atomic(out_dir / CARD_NAME, card)
    return load_model_card(out_dir)


def quantize_model(model_dir: str | os.PathLike, out_dir: str | os.PathLike, crops: np.ndarray,
                   **options) -> dict:
    """Write the int8 copy of a model folder into ``out_dir`` (``quantize_graph`` with ``options``).

    Returns the new, validated card; raises shared.errors.ModelCardError when
    the source does not match its card.
    """
    model_dir, out_dir = Path(model_dir), Path(out_dir)
    load_model_card(model_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    graph = out_dir / f"{ONNX_NAME}.int8-{os.getpid()}"
    settings = quantize_graph(model_dir / ONNX_NAME, graph, crops, **options)
    return _write_copy(model_dir, out_dir, graph, "quantize", settings)


def optimize_model(model_dir: str | os.PathLike, out_dir: str | os.PathLike) -> dict:
    """Write the copy of a model folder whose graph onnxruntime has rewritten offline ("extended" level).

    Returns the new, validated card. The level is the portable one: the
    "all" level adds layouts chosen for the CPU it runs on.
    """
    import onnxruntime as ort

    model_dir, out_dir = Path(model_dir), Path(out_dir)
    load_model_card(model_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    graph = out_dir / f"{ONNX_NAME}.opt-{os.getpid()}"
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED
    options.optimized_model_filepath = str(graph)
    ort.InferenceSession(str(model_dir / ONNX_NAME), options, providers=["CPUExecutionProvider"])
    return _write_copy(model_dir, out_dir, graph, "optimize", {"graph_optimization_level": "extended"})


def answer_agreement(reference_dir: str | os.PathLike, model_dir: str | os.PathLike, crops: np.ndarray,
                     batch: int = 16) -> dict:
    """How far one model folder answers from another on the same crops.

    crops: (N, 3, 220, 220) float32 RGB 0..255. Returns the top-1 2D joint
    distance in px of the 220 frame (mean, p90, max over the N * 14 joints),
    the top-1 3D joint distance in mm (same), the share of crops whose top-1
    class is the same, and the largest top-1 score difference.
    """

    answers = []
    for folder in (reference_dir, model_dir):
        predictor = OnnxPredictor(folder, threads=1)
        parts = [predictor.predict(crops[i:i + batch]) for i in range(0, len(crops), batch)]
        answers.append({name: np.concatenate([p[name][:, 0] for p in parts]) for name in OUTPUT_NAMES})
    ref, got = answers
    d2 = np.linalg.norm(ref["poses_2d"] - got["poses_2d"], axis=-1)
    d3 = np.linalg.norm(ref["poses_3d"] - got["poses_3d"], axis=-1)

    def stats(d: np.ndarray) -> dict:
        return {"mean": float(d.mean()), "p90": float(np.percentile(d, 90)), "max": float(d.max())}

    return {"crops": int(len(crops)), "pose_2d_px": stats(d2), "pose_3d_mm": stats(d3),
            "top1_class_same": float(np.mean(ref["class_ids"] == got["class_ids"])),
            "top1_score_max_difference": float(np.abs(ref["scores"] - got["scores"]).max())}


def add_parsers(sub) -> None:
    """The ``quantize`` and ``optimize`` subcommands of ``python -m services.train``."""
    p_q = sub.add_parser("quantize", help="an int8 copy of a model folder, calibrated on photo crops")
    p_q.add_argument("--model", type=Path, required=True, help="the model folder to copy (model.onnx + model.json)")
    p_q.add_argument("--out", type=Path, required=True, help="the model folder to write")
    p_q.add_argument("--lsp", type=Path, required=True, help="an LSP-format folder whose photos calibrate")
    p_q.add_argument("--include-ids", type=Path, help="JSON id list: calibrate on these photos only")
    p_q.add_argument("--exclude-ids", type=Path, help="JSON id list: never on these (e.g. the held-out ones)")
    p_q.add_argument("--count", type=int, default=200, help="calibration crops (default 200)")
    p_q.add_argument("--seed", type=int, default=0, help="which photos are drawn")
    p_q.add_argument("--method", choices=CALIBRATION_METHODS, default="minmax", help="how ranges are read")
    p_q.add_argument("--reduce-range", action="store_true", help="7-bit weights")
    p_q.add_argument("--quantize-all", dest="keep_float", action="store_const", const=(), default=KEEP_FLOAT,
                     help="quantize the heatmap and class layers too (faster by little, less accurate)")
    p_q.add_argument("--check", type=int, default=100,
                     help="also measure the agreement with the source on this many other crops (0: no)")
    p_o = sub.add_parser("optimize", help="a copy of a model folder with its graph optimised offline")
    p_o.add_argument("--model", type=Path, required=True, help="the model folder to copy")
    p_o.add_argument("--out", type=Path, required=True, help="the model folder to write")


def run_command(name: str, args: dict) -> dict:
    """Run ``quantize`` or ``optimize`` with the parsed options; returns what the CLI prints."""

    if name == "optimize":
        card = optimize_model(args["model"], args["out"])
        return {"out": str(args["out"]), "version": card["version"], "derived": card["derived"]}
    include = read_id_list(args["include_ids"]) if args["include_ids"] else None
    exclude = read_id_list(args["exclude_ids"]) if args["exclude_ids"] else None
    crops = calibration_crops(args["lsp"], args["count"], args["seed"], include, exclude)
    card = quantize_model(args["model"], args["out"], crops, method=args["method"],
                          reduce_range=args["reduce_range"], keep_float=args["keep_float"])
    result = {"out": str(args["out"]), "version": card["version"], "derived": card["derived"]}
    if args["check"]:
        # Other photos than the calibration's: another seed, the calibration ones left out.
        check = calibration_crops(args["lsp"], args["check"] + args["count"], args["seed"] + 1, include, exclude)
        calib = {c.tobytes() for c in crops}
        check = np.stack([c for c in check if c.tobytes() not in calib][:args["check"]])
        result["agreement"] = answer_agreement(args["model"], args["out"], check)
    return result
