"""MediaPipe BlazePose in-process on JPEG crops: the latency that ``benchmarks/infer_load.py`` compares with.

    .venv-mediapipe/bin/python -m benchmarks.mediapipe_speed CROP_DIR [--duration 10] [--warmup 1]

Runs in MediaPipe's own venv (``scripts/mediapipe_baseline.sh`` makes it), so
it needs only mediapipe, OpenCV and numpy. One request is what the project's
``/estimate`` does for a client, done in-process: decode the JPEG, convert
to RGB and run ``mp.solutions.pose.Pose(static_image_mode=True,
model_complexity=1)`` (the person detector and the "full" landmark model,
as ``services.train.evaluate.MediaPipePredictor`` runs it) on it. The crops
(``*.jpg`` of CROP_DIR, in name order) are cycled for ``--duration`` seconds
after ``--warmup``. Prints one JSON line: latencies in ms (p50, p90, p99),
runs per second, crops with no person found.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np


def time_blazepose(jpegs: list[bytes], duration_s: float, warmup_s: float, model_complexity: int = 1) -> dict:
    """Run BlazePose on the decoded ``jpegs`` in turn; returns the statistics of the module docstring."""
    import mediapipe as mp

    latencies: list[float] = []
    misses = 0
    with mp.solutions.pose.Pose(static_image_mode=True, model_complexity=model_complexity) as pose:
        start_at = time.perf_counter() + warmup_s
        stop_at = start_at + duration_s
        i = 0
        while (now := time.perf_counter()) < stop_at:
            image = cv2.imdecode(np.frombuffer(jpegs[i % len(jpegs)], np.uint8), cv2.IMREAD_COLOR)
            found = pose.process(cv2.cvtColor(image, cv2.COLOR_BGR2RGB)).pose_landmarks is not None
            if now >= start_at:
                latencies.append((time.perf_counter() - now) * 1e3)
                misses += not found
            i += 1
    lat = np.array(latencies)
    p50, p90, p99 = np.percentile(lat, [50, 90, 99]) if len(lat) else (float("nan"),) * 3
    return {"runs": int(len(lat)), "no_person": int(misses), "runs_per_s": round(len(lat) / duration_s, 1),
            "p50_ms": round(float(p50), 2), "p90_ms": round(float(p90), 2), "p99_ms": round(float(p99), 2),
            "model_complexity": model_complexity, "mediapipe": mp.__version__}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("crops", type=Path, help="a folder of *.jpg crops")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds measured (default 10)")
    parser.add_argument("--warmup", type=float, default=1.0, help="seconds before measuring (default 1)")
    parser.add_argument("--model-complexity", type=int, choices=(0, 1, 2), default=1)
    args = parser.parse_args(argv)
    jpegs = [p.read_bytes() for p in sorted(args.crops.glob("*.jpg"))]
    if not jpegs:
        parser.error(f"no *.jpg in {args.crops}")
    print(json.dumps(time_blazepose(jpegs, args.duration, args.warmup, args.model_complexity)))


if __name__ == "__main__":
    main()
