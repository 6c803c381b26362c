"""``make demo``: the whole job on the in-repo sample, start to finish.

1. Start the synth API and two RQ workers (Redis is started by the Makefile).
2. Submit a /synthesize job on data/sample (CMU BVH + LSPET sample) and show progress.
3. Train a small pose classifier on the shards for a short time and export it.
4. Start infer on the shipped default model (``--fresh``: on the model just
   trained), send a sample crop, print the top-3 hypotheses and write the
   rendered PNG.
5. Stop everything it started.

Everything it writes goes under var/demo/, which it clears first, so running
it twice gives the same result.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from contextlib import ExitStack
from pathlib import Path

import httpx

from scripts.processes import child_process, uvicorn_server

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "data" / "sample"
OUT = REPO / "var" / "demo"
DEFAULT_MODEL = REPO / "models" / "default"


def say(msg: str) -> None:
    print(f"\n== {msg}", flush=True)


def serve(stack: ExitStack, app: str, env: dict[str, str], name: str, ready: str) -> str:
    """Start an app (its log in var/demo/logs); exit with the log's path if it does not get ready."""
    log = OUT / "logs" / f"{name}.log"
    try:
        return stack.enter_context(uvicorn_server(app, env, ready, timeout_s=30.0, log=log))
    except RuntimeError as e:
        sys.exit(f"{name} did not start ({e}); see {log}")


def synthesize(stack: ExitStack, redis_url: str, args: argparse.Namespace) -> Path:
    env = {"SYNTH_REDIS_URL": redis_url, "SYNTH_DATA_ROOT": str(SAMPLE), "SYNTH_OUTPUT_ROOT": str(OUT)}
    say("starting the synth API and 2 workers")
    api = serve(stack, "services.synth.api:app", env, "synth-api", "/readyz")
    for i in range(2):
        stack.enter_context(child_process([sys.executable, "-m", "services.synth.worker"], env,
                                          OUT / "logs" / f"synth-worker-{i}.log"))
    spec = {"mocap_sources": [{"format": "bvh", "path": "cmu"}],
            "image_sources": [{"format": "lsp", "path": "lspet-sample"}],
            "num_poses": args.poses, "views_per_pose": args.views, "seed": 0,
            "shard_size": 100, "output": f"shards-{int(time.time())}"}
    say(f"POST /synthesize {json.dumps(spec)}")
    r = httpx.post(api + "/synthesize", json=spec, timeout=30)
    r.raise_for_status()
    status_url = r.json()["status_url"]
    print(f"202 Accepted: {status_url}")
    while True:
        status = httpx.get(status_url, timeout=30).json()
        p = status["progress"]
        print(f"\r{status['state']:>9}: {p['done']:>5}/{p['total']} images, "
              f"{p['chunks_done']}/{p['chunks_total']} shards", end="", flush=True)
        if status["state"] in ("finished", "failed", "cancelled"):
            break
        time.sleep(1)
    print()
    if status["state"] != "finished":
        sys.exit(f"synthesis {status['state']}: {status.get('failure') or status['errors']}")
    # Each run claims a new output name: the job registry in Redis remembers old ones.
    return OUT / spec["output"]


def train(shards: Path, args: argparse.Namespace) -> Path:
    run_dir, model_dir = OUT / "train", OUT / "model"
    say(f"training a compact classifier (K={args.classes}, {args.steps} steps) on {shards}")
    cmd = [sys.executable, "-m", "services.train", "fit", "--shards", str(shards), "--arch", "compact",
           "--num-classes", str(args.classes), "--max-steps", str(args.steps), "--batch-size", "32",
           "--run-dir", str(run_dir), "--num-workers", "1", "--warmup-steps", "20",
           "--checkpoint-every", "100", "--eval-every", str(args.steps), "--val-batches", "4"]
    subprocess.run(cmd, cwd=REPO, check=True)
    say(f"exporting to {model_dir}")
    subprocess.run([sys.executable, "-m", "services.train", "export", "--checkpoint", str(run_dir),
                    "--out", str(model_dir)], cwd=REPO, check=True)
    return model_dir


def estimate(stack: ExitStack, model_dir: Path) -> None:
    say(f"starting infer on {model_dir.relative_to(REPO)}")
    api = serve(stack, "services.infer.app:app", {"INFER_MODEL_DIR": str(model_dir)}, "infer", "/readyz")
    crop = sorted((SAMPLE / "crops").glob("*.jpg"))[0]
    say(f"POST /estimate?k=3 with {crop.relative_to(REPO)}")
    with open(crop, "rb") as f:
        r = httpx.post(api + "/estimate", params={"k": 3}, files={"image": (crop.name, f, "image/jpeg")}, timeout=30)
    r.raise_for_status()
    answer = r.json()
    print(f"model {answer['model']['id']} (K={answer['model']['num_classes']}), image {answer['image_size']}, "
          f"{answer['timing_ms']['total']:.1f} ms")
    joints = answer["joints"]
    for h in answer["hypotheses"]:
        head = h["pose_3d"][joints.index("head_top")]
        print(f"  #{h['rank']}: class {h['class_id']:>5}  score {h['score']:.3f}  "
              f"head_top at ({head[0]:.0f}, {head[1]:.0f}, {head[2]:.0f}) mm")
    with open(crop, "rb") as f:
        r = httpx.post(api + "/estimate/render", params={"k": 3}, files={"image": (crop.name, f, "image/jpeg")},
                       timeout=30)
    r.raise_for_status()
    png = OUT / "estimate.png"
    png.write_bytes(r.content)
    print(f"rendered estimate: {png.relative_to(REPO)}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fresh", action="store_true", help="serve the model trained by this demo")
    parser.add_argument("--poses", type=int, default=40)
    parser.add_argument("--views", type=int, default=15)
    parser.add_argument("--classes", type=int, default=16)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--redis-url", default=os.environ.get("DEMO_REDIS_URL", "redis://127.0.0.1:6379/0"))
    args = parser.parse_args(argv)
    start = time.monotonic()
    shutil.rmtree(OUT, ignore_errors=True)
    with ExitStack() as stack:
        shards = synthesize(stack, args.redis_url, args)
        stack.close()  # the synth services are not needed any more
        model_dir = train(shards, args)
        estimate(stack, model_dir if args.fresh else DEFAULT_MODEL)
    say(f"done in {time.monotonic() - start:.0f} s; everything it started is stopped")


if __name__ == "__main__":
    main()
