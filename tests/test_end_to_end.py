"""The whole product on the in-repo sample: synth API + worker -> shards -> train -> export -> infer.

Real Redis, real HTTP (uvicorn), a real worker process and the real CLIs; a
tiny job and a tiny K so that it runs in well under a minute.
"""

from __future__ import annotations

import json
import subprocess
import sys

import httpx
import pytest

from shared.shards import list_shards
from shared.skeleton import JOINTS
from tests.services.synth.support import start_worker, wait_for
from tests.support import REPO, stop_process, uvicorn_server

SAMPLE = REPO / "data" / "sample"


def run_cli(*args: str) -> dict:
    done = subprocess.run([sys.executable, "-m", "services.train", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_synthesize_train_export_estimate(tmp_path, redis_url):
    env = {"SYNTH_REDIS_URL": redis_url, "SYNTH_DATA_ROOT": str(SAMPLE), "SYNTH_OUTPUT_ROOT": str(tmp_path)}
    spec = {"mocap_sources": [{"format": "bvh", "path": "cmu/walk"}],
            "image_sources": [{"format": "lsp", "path": "lspet-sample"}],
            "num_poses": 6, "views_per_pose": 8, "seed": 3, "shard_size": 16, "output": "shards"}
    worker = start_worker(env, tmp_path / "worker.log")
    try:
        with uvicorn_server("services.synth.api:app", env) as synth:
            r = httpx.post(f"{synth}/synthesize", json=spec, timeout=30)
            assert r.status_code == 202, r.text
            status_url = r.json()["status_url"]
            status = wait_for(lambda: (s := httpx.get(status_url, timeout=30).json())["state"] in
                              ("finished", "failed") and s, 300, "the synthesis job")
    finally:
        stop_process(worker)
    assert status["state"] == "finished", status
    assert status["progress"]["done"] == 48 and len(status["shards"]) == 3
    shards = tmp_path / "shards"
    assert [p.name for p in list_shards(shards)] == status["shards"]

    run_dir, model_dir = tmp_path / "run", tmp_path / "model"
    fit = run_cli("fit", "--shards", str(shards), "--run-dir", str(run_dir), "--arch", "compact",
                  "--num-classes", "4", "--max-steps", "6", "--batch-size", "8", "--num-workers", "0",
                  "--warmup-steps", "1", "--eval-every", "6", "--val-batches", "1", "--val-fraction", "0.2")
    assert fit["step"] == 6 and fit["num_classes"] == 4
    card = run_cli("export", "--checkpoint", str(run_dir), "--out", str(model_dir))
    assert card["num_classes"] == 4

    crop = sorted((SAMPLE / "crops").glob("*.jpg"))[0]
    with uvicorn_server("services.infer.app:app", {"INFER_MODEL_DIR": str(model_dir)}, ready_path="/readyz") as infer:
        r = httpx.post(f"{infer}/estimate", params={"k": 3},
                       files={"image": (crop.name, crop.read_bytes(), "image/jpeg")}, timeout=30)
        assert r.status_code == 200, r.text
        answer = r.json()
        assert answer["model"]["id"] == card["id"] and answer["model"]["num_classes"] == 4
        assert answer["joints"] == list(JOINTS) and answer["image_size"] == [220, 220]
        hyps = answer["hypotheses"]
        assert [h["rank"] for h in hyps] == [1, 2, 3]
        assert all(a["score"] >= b["score"] for a, b in zip(hyps, hyps[1:]))
        assert all(len(h["pose_3d"]) == 14 and len(h["pose_2d"]) == 14 for h in hyps)
