"""The contract (docs/design.md) of POST /estimate (and the other routes) over real HTTP.

The server runs the fixture model (scripts/fixture_model.py), whose
answer can be computed by hand: class scores are a softmax of a linear map of
the crop's mean normalised RGB colour, and each class's 2D pose is a known
array in the 220 frame.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from scripts.fixture_model import MEAN, STD, example_crop, make_params
from services.infer.schemas import EXAMPLE_ESTIMATE, EstimateResponse
from shared.skeleton import JOINTS
from tests.services.infer.support import encode, upload, uniform
from tests.support import uvicorn_server

PARAMS = make_params()
UNITS = {"pose_3d": "mm, camera frame, torso-centred", "pose_2d": "px, input image"}


def reference_scores(crop_bgr: np.ndarray) -> np.ndarray:
    """The fixture's softmax over all K classes for a 220x220 BGR crop (numpy, float64)."""
    rgb_mean = crop_bgr[..., ::-1].reshape(-1, 3).mean(axis=0)
    logits = ((rgb_mean - np.array(MEAN)) / np.array(STD)) @ PARAMS["weight"].astype(float) + PARAMS["bias"]
    e = np.exp(logits - logits.max())
    return e / e.sum()


def test_estimate_answers_every_design_field(client: httpx.Client, model_dir: Path) -> None:
    image = example_crop(160, 240)
    r = client.post("/estimate", params={"k": 3}, files=upload(encode(image)))
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/json"
    body = r.json()
    card = json.loads((model_dir / "model.json").read_text())
    assert list(body) == ["model", "joints", "image_size", "hypotheses", "units", "timing_ms"]
    assert body["model"] == {"id": card["id"], "version": card["version"], "num_classes": 20}
    assert body["joints"] == list(JOINTS)
    assert body["image_size"] == [160, 240]
    assert body["units"] == UNITS
    assert list(body["timing_ms"]) == ["decode", "model", "total"]
    assert all(v >= 0 for v in body["timing_ms"].values())
    assert body["timing_ms"]["total"] >= body["timing_ms"]["model"]
    hyps = body["hypotheses"]
    assert [h["rank"] for h in hyps] == [1, 2, 3]
    for h in hyps:
        assert list(h) == ["rank", "class_id", "score", "pose_3d", "pose_2d"]
        assert isinstance(h["class_id"], int) and 0 <= h["class_id"] < 20
        assert np.array(h["pose_3d"]).shape == (14, 3)
        assert np.array(h["pose_2d"]).shape == (14, 2)
    scores = [h["score"] for h in hyps]
    assert scores == sorted(scores, reverse=True) and 0 < scores[-1] <= scores[0] <= 1


def test_estimate_k_defaults_to_5(client: httpx.Client) -> None:
    r = client.post("/estimate", files=upload(encode(example_crop())))
    assert [h["rank"] for h in r.json()["hypotheses"]] == [1, 2, 3, 4, 5]


def test_estimate_matches_a_brute_force_reference(client: httpx.Client) -> None:
    # A 220x220 crop with pad 1 is letterboxed by the identity, so the model sees it as is.
    image = cv2.resize(example_crop(), (220, 220), interpolation=cv2.INTER_AREA)
    r = client.post("/estimate", params={"k": 20}, files=upload(encode(image)))
    hyps = r.json()["hypotheses"]
    probs = reference_scores(image)
    order = np.argsort(-probs)
    assert [h["class_id"] for h in hyps] == order.tolist()
    np.testing.assert_allclose([h["score"] for h in hyps], probs[order], atol=1e-5)  # float32 means
    assert sum(h["score"] for h in hyps) == pytest.approx(1.0, abs=1e-5)  # all K: a distribution
    for h in hyps:
        np.testing.assert_allclose(h["pose_3d"], PARAMS["poses_3d"][h["class_id"]], atol=1e-3)
        np.testing.assert_allclose(h["pose_2d"], PARAMS["poses_2d"][h["class_id"]], atol=1e-3)


@pytest.mark.parametrize(("bgr", "best"), [((0, 0, 255), 0), ((0, 255, 0), 1), ((255, 0, 0), 2)])
def test_estimate_feeds_the_model_rgb(client: httpx.Client, bgr: tuple, best: int) -> None:
    # Fixture classes 0, 1, 2 answer to R, G, B: a swapped channel order would swap 0 and 2.
    r = client.post("/estimate", params={"k": 1}, files=upload(encode(uniform(64, 64, bgr))))
    assert r.json()["hypotheses"][0]["class_id"] == best


@pytest.mark.parametrize(("width", "height", "pad"), [(300, 150, 1.0), (300, 150, 1.4), (150, 300, 1.0),
                                                      (150, 300, 2.5)])
def test_pose_2d_is_in_the_uploaded_image_frame(client: httpx.Client, width: int, height: int,
                                                pad: float) -> None:
    image = cv2.resize(example_crop(), (width, height))
    r = client.post("/estimate", params={"k": 4, "pad": pad}, files=upload(encode(image, ".jpg"), "image/jpeg"))
    body = r.json()
    assert body["image_size"] == [width, height]
    # By hand: the square has side max(w, h) * pad around (w/2, h/2) and becomes
    # 220 px, so crop point p is image point (w/2, h/2) + (p - 110) * side / 220.
    side = max(width, height) * pad
    for h in body["hypotheses"]:
        p220 = PARAMS["poses_2d"][h["class_id"]].astype(float)
        expected = np.array([width / 2, height / 2]) + (p220 - 110.0) * side / 220.0
        np.testing.assert_allclose(h["pose_2d"], expected, atol=2e-3)
        # The fixture's 2D torso centre is (110, 110) in the crop: the image centre.
        torso = np.array(h["pose_2d"])[[2, 3, 8, 9]].mean(axis=0)
        np.testing.assert_allclose(torso, [width / 2, height / 2], atol=2e-3)


def test_pose_2d_known_point_by_hand(client: httpx.Client) -> None:
    # 300x150, pad 1.4: side 420, so 420/220 image px per crop px around (150, 75).
    image = cv2.resize(example_crop(), (300, 150))
    body = client.post("/estimate", params={"k": 1, "pad": 1.4}, files=upload(encode(image))).json()
    hyp = body["hypotheses"][0]
    u220, v220 = PARAMS["poses_2d"][hyp["class_id"], JOINTS.index("head_top")].astype(float)
    assert hyp["pose_2d"][JOINTS.index("head_top")] == pytest.approx(
        [150 + (u220 - 110) * 420 / 220, 75 + (v220 - 110) * 420 / 220], abs=2e-3)


def test_openapi_example_is_a_real_answer(client: httpx.Client) -> None:
    EstimateResponse.model_validate(EXAMPLE_ESTIMATE)
    body = client.post("/estimate", params={"k": 2}, files=upload(encode(example_crop()))).json()
    example = dict(EXAMPLE_ESTIMATE)
    assert [h["score"] for h in body["hypotheses"]] == pytest.approx(
        [h["score"] for h in example["hypotheses"]], rel=1e-5)
    for answer in (body, example):
        answer.pop("timing_ms")
        answer["hypotheses"] = [{**h, "score": None} for h in answer["hypotheses"]]
    assert body == example


def test_render_draws_the_answer_as_png(client: httpx.Client) -> None:
    r = client.post("/estimate/render", params={"pad": 1.2}, files=upload(encode(example_crop(160, 240))))
    assert r.status_code == 200
    assert r.headers["content-type"] == "image/png"
    picture = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    # Three hypotheses x (front, side) views of 160 px in 2 columns: a 488 x 326 panel;
    # the 160x240 image is scaled to 488 px high, 325 px wide.
    assert picture.shape == (488, 325 + 326, 3)


def test_render_of_a_long_strip_stays_bounded(client: httpx.Client) -> None:
    r = client.post("/estimate/render", files=upload(encode(example_crop(20000, 10))))
    assert r.status_code == 200
    picture = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    # The strip is scaled to MAX_RENDER_WIDTH = 1600 px wide (0.8 px high), beside the 326 px panel.
    assert picture.shape == (488, 1600 + 326, 3)


def test_health_ready_and_model_card(client: httpx.Client, model_dir: Path) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json() == {"status": "ready"}
    assert client.get("/model").json() == json.loads((model_dir / "model.json").read_text())


def _metric(text: str, name: str, **labels: str) -> float:
    """The value of one sample in Prometheus text, 0 when absent."""
    for line in text.splitlines():
        m = re.fullmatch(rf"{name}(?:\{{(.*)\}})? (\S+)", line)
        if m and dict(re.findall(r'(\w+)="([^"]*)"', m.group(1) or "")) == labels:
            return float(m.group(2))
    return 0.0


def test_metrics_count_requests_latency_and_errors(client: httpx.Client) -> None:
    before = client.get("/metrics").text
    client.post("/estimate", files=upload(encode(example_crop())))
    client.post("/estimate", params={"k": 0}, files=upload(encode(example_crop())))
    r = client.get("/metrics")
    assert r.headers["content-type"].startswith("text/plain")
    after = r.text
    ok = {"method": "POST", "route": "/estimate", "status": "200"}
    bad = {"method": "POST", "route": "/estimate", "status": "422"}
    assert _metric(after, "infer_requests_total", **ok) == _metric(before, "infer_requests_total", **ok) + 1
    assert _metric(after, "infer_requests_total", **bad) == _metric(before, "infer_requests_total", **bad) + 1
    errors = {"route": "/estimate", "status": "422"}
    assert _metric(after, "infer_errors_total", **errors) == _metric(before, "infer_errors_total", **errors) + 1
    count = {"route": "/estimate"}
    assert (_metric(after, "infer_request_duration_seconds_count", **count)
            == _metric(before, "infer_request_duration_seconds_count", **count) + 2)
    assert _metric(after, "infer_request_duration_seconds_bucket", route="/estimate", le="+Inf") >= 2
    assert _metric(after, "infer_model_duration_seconds_count") >= 1


def test_model_card_names_no_host_paths_and_no_command_lines(model_dir: Path, tmp_path: Path) -> None:
    card = json.loads((model_dir / "model.json").read_text())
    card["training"] = {"command": "python -m services.train fit --run-dir /srv/build/run-7 --seed 3",
                        "weights": {"path": "/srv/build/models/default/weights.pt", "sha256": "ab"},
                        "inputs": ["/srv/build/var/shards", "relative/shards"],
                        "note": "trained on /srv/build/var/lifted for 3000 steps"}
    built = tmp_path / "model"
    built.mkdir()
    (built / "model.onnx").write_bytes((model_dir / "model.onnx").read_bytes())
    (built / "model.json").write_text(json.dumps(card))
    env = {"INFER_MODEL_DIR": str(built), "INFER_INTRA_OP_THREADS": "1"}
    with uvicorn_server("services.infer.app:app", env, ready_path="/readyz") as base:
        r = httpx.get(f"{base}/model", timeout=30)
    assert r.status_code == 200
    assert "/srv" not in r.text and "--run-dir" not in r.text
    shown = r.json()["training"]
    assert shown == {"weights": {"path": "weights.pt", "sha256": "ab"}, "inputs": ["shards", "relative/shards"],
                     "note": "trained on lifted for 3000 steps"}
    assert r.json()["top_k"] == card["top_k"]
