"""Helpers of the synth service tests: specs over the fixture, worker processes, checks."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from shared.camera import CROP_SIZE
from shared.shards import decode_jpeg, iter_shard
from shared.skeleton import NUM_JOINTS
from tests.support import FIXTURES, REPO

SYNTH_FIXTURE = FIXTURES / "synth"
PROBLEM_JSON = "application/problem+json"


def fixture_spec(**overrides) -> dict:
    """A job spec over the in-repo fixture (paths relative to a data root made by ``data_root``)."""
    spec = {"mocap_sources": [{"format": "bvh", "path": "mocap/walk.bvh"}],
            "image_sources": [{"format": "lsp", "path": "lsp"}],
            "num_poses": 4, "views_per_pose": 5, "seed": 7, "shard_size": 8, "output": "run-a"}
    spec.update(overrides)
    return spec


def start_worker(env: dict[str, str], log_path: Path) -> subprocess.Popen:
    """``python -m services.synth.worker`` as a real subprocess, its output in log_path."""
    log = open(log_path, "ab")
    return subprocess.Popen([sys.executable, "-m", "services.synth.worker", "--log-level", "INFO"],
                            cwd=REPO, env={**os.environ, **env}, stdout=log, stderr=subprocess.STDOUT)


def wait_for(predicate: Callable[[], object], timeout_s: float, what: str, interval_s: float = 0.05):
    """Poll until predicate() is truthy; return its value (AssertionError after timeout_s)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s}s waiting for {what}")
        time.sleep(interval_s)


def read_samples(folder: Path, shard_names: list[str]) -> list[tuple[str, bytes, dict]]:
    """Every sample of the named shards, each shard read completely (raises on any damage)."""
    return [s for name in shard_names for s in iter_shard(folder / name)]


def check_sample(jpeg: bytes, label: dict) -> None:
    """One sample has a 220x220 image and a label with the shapes of docs/design.md."""
    assert decode_jpeg(jpeg).shape == (CROP_SIZE, CROP_SIZE, 3)
    assert len(label["pose_2d"]) == NUM_JOINTS and all(len(p) == 2 for p in label["pose_2d"])
    assert len(label["pose_3d"]) == NUM_JOINTS and all(len(p) == 3 for p in label["pose_3d"])
    assert len(label["visibility"]) == NUM_JOINTS and set(label["visibility"]) <= {0, 1}
    assert set(label["camera"]) >= {"azimuth_deg", "elevation_deg", "focal_px", "distance_mm"}
    assert isinstance(label["mocap"]["id"], str) and isinstance(label["mocap"]["frame"], int)
    assert len(label["source_ids"]) == NUM_JOINTS and all(isinstance(i, str) for i in label["source_ids"])


def assert_problem(response, status: int, type_suffix: str) -> dict:
    """The response is an RFC 9457 problem of this status and type; returns its body."""
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith(PROBLEM_JSON)
    body = response.json()
    assert body["status"] == status
    assert body["type"].endswith(type_suffix), body
    assert body["title"] and body["detail"]
    return body
