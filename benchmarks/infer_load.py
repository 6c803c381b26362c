"""Load benchmark of the inference API: N concurrent clients posting a 220x220 JPEG crop.

    python -m benchmarks.infer_load --fixture-model            # service overhead (tiny test model)
    python -m benchmarks.infer_load --model-dir models/default # the real model
    python -m benchmarks.infer_load --url http://127.0.0.1:8000

Without --url it starts ``uvicorn services.infer.app:app`` itself on a free
loopback port (one worker) and stops it afterwards. Each client is a thread
with its own keep-alive connection; each level of concurrency runs for
--duration seconds after a short warm-up. It prints a table of latency
percentiles (end to end, as the client sees them), requests per second and
errors, then the same as one JSON line, with the targets of docs/design.md (p50 <= 15 ms at
concurrency 1, >= 50 requests/s at concurrency 8, no errors) and whether they hold.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import threading
import time
from contextlib import nullcontext
from pathlib import Path

import cv2
import httpx
import numpy as np

from scripts.processes import uvicorn_server


REPO = Path(__file__).resolve().parents[1]
TARGET_P50_MS_AT_1 = 15.0
TARGET_RPS_AT_8 = 50.0


def make_crop_jpeg(size: int = 220, seed: int = 0) -> bytes:
    """A size x size JPEG (quality 90) with smooth shading and edges, like a photo crop."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (size // 20, size // 20, 3), dtype=np.uint8)
    image = cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
    cv2.ellipse(image, (size // 2, size // 2), (size // 6, size // 3), 0, 0, 360, (40, 40, 200), -1, cv2.LINE_AA)
    image = cv2.add(image, rng.integers(0, 12, image.shape, dtype=np.uint8))  # sensor-like noise
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


def started_server(model_dir: Path, threads: int, extra: list[str]):
    """uvicorn over model_dir on a free port, ready within 120 s (a context manager yielding its base URL)."""
    env = {"INFER_MODEL_DIR": str(model_dir), "INFER_INTRA_OP_THREADS": str(threads)}
    return uvicorn_server("services.infer.app:app", env, "/readyz", timeout_s=120.0, log=Path(os.devnull),
                          extra=["--no-access-log", *extra])


def run_level(base: str, jpeg: bytes, concurrency: int, duration_s: float, warmup_s: float) -> dict:
    """Run one level of concurrency; return its statistics (latencies in ms)."""
    latencies: list[list[float]] = [[] for _ in range(concurrency)]
    server_ms: list[list[float]] = [[] for _ in range(concurrency)]
    errors = [0] * concurrency
    start_at = time.perf_counter() + warmup_s
    stop_at = start_at + duration_s
    files = {"image": ("crop.jpg", jpeg, "image/jpeg")}

    def client(i: int) -> None:
        with httpx.Client(base_url=base, timeout=30.0) as c:
            while (now := time.perf_counter()) < stop_at:
                try:
                    r = c.post("/estimate", files=files)
                    ok = r.status_code == 200
                    total = r.json()["timing_ms"]["total"] if ok else None
                except httpx.HTTPError:
                    ok, total = False, None
                if now >= start_at:  # requests begun during the warm-up are not counted
                    latencies[i].append((time.perf_counter() - now) * 1e3)
                    if ok:
                        server_ms[i].append(total)
                    else:
                        errors[i] += 1

    workers = [threading.Thread(target=client, args=(i,)) for i in range(concurrency)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    lat = np.concatenate([np.array(x, float) for x in latencies]) if any(latencies) else np.zeros(0)
    srv = np.concatenate([np.array(x, float) for x in server_ms]) if any(server_ms) else np.zeros(0)
    p50, p90, p99 = np.percentile(lat, [50, 90, 99]) if len(lat) else (float("nan"),) * 3
    return {"concurrency": concurrency, "requests": int(len(lat)), "errors": int(sum(errors)),
            "requests_per_s": round(len(lat) / duration_s, 1), "p50_ms": round(float(p50), 2),
            "p90_ms": round(float(p90), 2), "p99_ms": round(float(p99), 2),
            "server_total_p50_ms": round(float(np.median(srv)), 2) if len(srv) else None}


def print_table(results: list[dict]) -> None:
    head = ("concurrency", "requests", "errors", "req/s", "p50 ms", "p90 ms", "p99 ms", "server p50 ms")
    keys = ("concurrency", "requests", "errors", "requests_per_s", "p50_ms", "p90_ms", "p99_ms",
            "server_total_p50_ms")
    print("  ".join(f"{h:>13}" for h in head))
    for r in results:
        print("  ".join(f"{r[k]!s:>13}" for k in keys))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--url", help="benchmark a running server instead of starting one")
    where.add_argument("--model-dir", type=Path, default=REPO / "models" / "default")
    where.add_argument("--fixture-model", action="store_true",
                       help="build the tiny test-fixture model and serve it (measures the service overhead)")
    parser.add_argument("--concurrency", default="1,8", help="comma-separated client counts (default 1,8)")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per level (default 10, at most 120)")
    parser.add_argument("--warmup", type=float, default=1.0, help="seconds before counting (default 1)")
    parser.add_argument("--intra-op-threads", type=int, default=0, help="INFER_INTRA_OP_THREADS of the server")
    parser.add_argument("--server-arg", action="append", default=[],
                        help="an extra uvicorn argument, e.g. --server-arg=--http=httptools")
    args = parser.parse_args(argv)
    levels = [int(c) for c in args.concurrency.split(",")]
    if not all(1 <= c <= 64 for c in levels) or not 0 < args.duration <= 120:
        parser.error("concurrency must be in 1..64 and duration in (0, 120] s")
    jpeg = make_crop_jpeg()

    with tempfile.TemporaryDirectory() as tmp:
        if args.url:
            server, model = nullcontext(args.url), "remote"
        else:
            model_dir = args.model_dir
            if args.fixture_model:
                from scripts.fixture_model import build_model_dir
                model_dir = build_model_dir(Path(tmp) / "model")
            if not (model_dir / "model.onnx").is_file():
                raise SystemExit(f"no model in {model_dir}: pass --model-dir, --fixture-model or --url")
            server = started_server(model_dir, args.intra_op_threads, args.server_arg)
            model = "fixture" if args.fixture_model else str(model_dir)
        with server as base:
            card = httpx.get(base + "/model", timeout=10).json()
            results = [run_level(base, jpeg, c, args.duration, args.warmup) for c in levels]

    print(f"infer load: {card.get('id')} {card.get('version')} (K={card.get('num_classes')}), "
          f"{len(jpeg)} byte 220x220 JPEG, {args.duration:g} s per level, {os.cpu_count()} CPUs")
    print_table(results)
    by_c = {r["concurrency"]: r for r in results}
    meets = {}
    if 1 in by_c:
        meets["p50_ms_at_1"] = by_c[1]["p50_ms"] <= TARGET_P50_MS_AT_1 and by_c[1]["errors"] == 0
    if 8 in by_c:
        meets["rps_at_8"] = by_c[8]["requests_per_s"] >= TARGET_RPS_AT_8 and by_c[8]["errors"] == 0
    print(json.dumps({"model": model, "model_id": card.get("id"), "image": "220x220 jpeg",
                      "image_bytes": len(jpeg), "cpus": os.cpu_count(), "python": platform.python_version(),
                      "duration_s": args.duration, "results": results,
                      "targets": {"p50_ms_at_1": TARGET_P50_MS_AT_1, "rps_at_8": TARGET_RPS_AT_8},
                      "meets_targets": meets}))


if __name__ == "__main__":
    main()
