"""Training and ONNX inference speed of every architecture on this machine.

    python -m benchmarks.train_bench
    python -m benchmarks.train_bench --steps 5 --batch-size 16 --num-classes 5000 --threads 2
    python -m benchmarks.train_bench --archs compact --precision fp32 bf16
    python -m benchmarks.train_bench --archs compact --context-blocks 0 3
    python -m benchmarks.train_bench --archs compact --context-blocks 3 --backbone-blocks 0 1
    python -m benchmarks.train_bench --archs compact --context-blocks 3 --backbone-blocks 2 \
        --global-context 1 --refine-blocks 0 3

Per (architecture, head):
- training images/s: AdamW steps (forward, loss, backward, update) on
  random 220x220 batches, after one untimed step; torch uses --threads.
  One column per --precision (``Settings.precision``: fp32, or the forward
  pass under bfloat16 autocast; bf16 is fast only where the CPU has
  AVX-512 BF16 or AMX, which the header line reports).
- the grown parts (``models.GROWABLE``), one row per combination of the
  values given: ``--context-blocks``, ``--global-context`` and
  ``--refine-blocks`` for the hybrid head's 2D branch (row suffixes ``+cN``,
  ``+gN``, ``+rN``), ``--backbone-blocks`` for every head (residual blocks
  after each tapped backbone layer, ``+bN``).
- the data path: images/s of ``ShardStream`` decoding and augmenting a toy
  shard set (one process, no DataLoader workers), shared by every model.
- ONNX inference: ``ExportGraph`` (softmax, top-k, class-mean gather) exported
  as served, run by onnxruntime with --threads intra-op threads at batch 1
  (p50 latency and images/s) and batch 16 (images/s).

Prints a table, then one JSON line (last line of the output).
"""

from __future__ import annotations

import argparse
import itertools
import json
import platform
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

import onnxruntime as ort
import torch

from scripts.toydata import write_toy_shards
from services.train.augment import Augment
from services.train.config import BRANCH_PARTS
from services.train.data import ShardStream, resolve_shards
from services.train.export import export_onnx
from services.train.graph import ExportGraph
from services.train.losses import batch_loss
from services.train.models import build_model
from services.train.runtime import resolve_precision


REPO = Path(__file__).resolve().parents[1]
MODELS = tuple((arch, head) for arch in ("compact", "alexnet") for head in ("classifier", "hybrid", "regressor"))


def train_speed(arch: str, head: str, k: int, batch: int, steps: int, precision: str = "fp32",
                grown: dict | None = None) -> float:
    """Training images/s; ``grown``: build_model's growable parts (``models.GROWABLE``)."""
    torch.manual_seed(0)
    net = build_model(arch, head, k, **(grown or {})).train()
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
    data = {"image": torch.randint(0, 256, (batch, 3, 220, 220), dtype=torch.uint8),
            "label": torch.randint(0, k, (batch,)), "pose_3d": torch.randn(batch, 14, 3) * 300,
            "pose_2d": torch.rand(batch, 14, 2) * 220, "visible": torch.ones(batch, 14, dtype=torch.bool)}
    autocast = resolve_precision(precision, torch.device("cpu"))
    times = []
    for i in range(steps + 1):
        start = time.perf_counter()
        loss, _ = batch_loss(net, head, data, torch.device("cpu"), autocast=autocast)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i:  # the first step allocates and warms up
            times.append(time.perf_counter() - start)
    return batch * len(times) / sum(times)


def onnx_speed(arch: str, head: str, k: int, threads: int, folder: Path, grown: dict | None = None) -> dict:
    torch.manual_seed(0)
    net = build_model(arch, head, k, **(grown or {})).eval()
    graph = ExportGraph(net) if head == "regressor" else ExportGraph(net, torch.randn(k, 14, 3),
                                                                     torch.randn(k, 14, 2))
    path = folder / f"{arch}-{head}.onnx"
    export_onnx(graph, path)
    options = ort.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    out: dict = {"onnx_mb": round(path.stat().st_size / 2 ** 20, 1)}
    for batch, runs in ((1, 40), (16, 5)):
        x = rng.uniform(0, 255, (batch, 3, 220, 220)).astype(np.float32)
        session.run(None, {"image": x})
        times = []
        for _ in range(runs):
            start = time.perf_counter()
            session.run(None, {"image": x})
            times.append(time.perf_counter() - start)
        out[f"b{batch}_images_per_s"] = round(batch / float(np.median(times)), 1)
        if batch == 1:
            out["b1_p50_ms"] = round(1000 * float(np.median(times)), 2)
    path.unlink()
    return out


def data_speed(folder: Path, samples: int) -> float:
    write_toy_shards(folder, samples, num_shards=2)
    stream = ShardStream(resolve_shards([folder]), "all", augment=Augment(), shuffle_buffer=32)
    start = time.perf_counter()
    n = sum(1 for _ in stream)
    return n / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3, help="timed training steps per model")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--num-classes", type=int, default=5000, help="K (paper: 5000)")
    parser.add_argument("--threads", type=int, default=2, help="torch and onnxruntime threads")
    parser.add_argument("--archs", nargs="+", default=["compact", "alexnet"])
    parser.add_argument("--precision", nargs="+", default=["fp32"], choices=["fp32", "bf16"],
                        help="training arithmetic, one column each")
    parser.add_argument("--context-blocks", nargs="+", type=int, default=[0],
                        help="hybrid head: context blocks of its 2D branch, one row each")
    parser.add_argument("--global-context", nargs="+", type=int, default=[0], choices=[0, 1],
                        help="hybrid head: whether its 2D branch reads the embedding, one row each")
    parser.add_argument("--refine-blocks", nargs="+", type=int, default=[0],
                        help="hybrid head: blocks of its 2D branch's refinement stage, one row each")
    parser.add_argument("--backbone-blocks", nargs="+", type=int, default=[0],
                        help="residual blocks after each tapped backbone layer, one row each")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        data_ips = data_speed(Path(tmp) / "shards", 64)
        for arch, head in MODELS:
            if arch not in args.archs:
                continue
            values = {part: getattr(args, part) if head == "hybrid" or part not in BRANCH_PARTS else [0]
                      for part in (*BRANCH_PARTS, "backbone_blocks")}
            for grown in (dict(zip(values, combo)) for combo in itertools.product(*values.values())):
                params = sum(p.numel() for p in build_model(arch, head, args.num_classes, **grown).parameters())
                name = head + "".join(f"+{f[0]}{n}" for f, n in grown.items() if n)
                row = {"arch": arch, "head": name, **grown, "params_m": round(params / 1e6, 2),
                       "train_images_per_s": {
                           precision: round(train_speed(arch, head, args.num_classes, args.batch_size, args.steps,
                                                        precision, grown), 1)
                           for precision in args.precision}}
                row.update(onnx_speed(arch, head, args.num_classes, args.threads, Path(tmp), grown))
                rows.append(row)
    cpu = platform.processor() or platform.machine()
    native_bf16 = resolve_precision("auto", torch.device("cpu")) is not None
    print(f"K = {args.num_classes}, batch {args.batch_size}, {args.threads} threads, {cpu}, "
          f"{'native' if native_bf16 else 'no native'} bf16")
    print(f"data path (decode + augment, 1 process): {data_ips:.0f} images/s")
    train_cols = "".join(f"{'train ' + p + ' img/s':>18}" for p in args.precision)
    w = max([22, *(len(r["arch"] + "/" + r["head"]) + 1 for r in rows)])
    head = f"{'model':<{w}}{'params M':>9}{train_cols}{'onnx MB':>9}{'b1 p50 ms':>10}{'b1 img/s':>10}{'b16 img/s':>10}"
    print(head)
    print("-" * len(head))
    for r in rows:
        train = "".join(f"{r['train_images_per_s'][p]:>18}" for p in args.precision)
        print(f"{r['arch'] + '/' + r['head']:<{w}}{r['params_m']:>9}{train}{r['onnx_mb']:>9}"
              f"{r['b1_p50_ms']:>10}{r['b1_images_per_s']:>10}{r['b16_images_per_s']:>10}")
    print(json.dumps({"num_classes": args.num_classes, "batch_size": args.batch_size, "threads": args.threads,
                      "native_bf16": native_bf16,
                      "data_images_per_s": round(data_ips, 1), "models": rows}))


if __name__ == "__main__":
    main()
