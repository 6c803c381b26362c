"""The synth job API over real HTTP (uvicorn subprocess) with a real Redis and real workers."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import uuid

import httpx
import pytest

from services.synth.api import app
from services.synth.config import get_settings
from shared.shards import iter_shard, list_shards, sha256_file
from tests.services.synth.support import SYNTH_FIXTURE, assert_problem, check_sample, fixture_spec, \
    read_samples, wait_for
from tests.support import REPO, free_port, uvicorn_server

APP = "services.synth.api:app"
TOKEN = "s3cret-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


# --- validation, auth and Redis-down: one server, no Redis behind it ---------------------------

@pytest.fixture(scope="module")
def offline_api(tmp_path_factory):
    """A server with a token, a small SYNTH_MAX_POSES and Redis pointed at a closed port.

    Everything it refuses here is refused before Redis is touched, except the
    503 cases, which are the point of the closed port.
    """
    tmp = tmp_path_factory.mktemp("offline")
    data = tmp / "data"
    for name in ("mocap", "lsp"):
        shutil.copytree(SYNTH_FIXTURE / name, data / name)
    (tmp / "secret").mkdir()
    (tmp / "secret" / "joints.mat").write_bytes(b"not yours")
    os.symlink(tmp / "secret", data / "escape")
    env = {"SYNTH_REDIS_URL": f"redis://127.0.0.1:{free_port()}/0", "SYNTH_DATA_ROOT": str(data),
           "SYNTH_OUTPUT_ROOT": str(tmp / "out"), "SYNTH_API_TOKEN": TOKEN, "SYNTH_MAX_POSES": "1000",
           "SYNTH_MAX_CHUNKS": "50"}
    with uvicorn_server(APP, env) as base:
        yield base


def post(base: str, spec: dict, headers: dict | None = AUTH) -> httpx.Response:
    return httpx.post(f"{base}/synthesize", json=spec, headers=headers, timeout=10)


@pytest.mark.parametrize("where", ["mocap_sources", "image_sources"])
def test_absolute_source_path_is_refused(offline_api, where):
    spec = fixture_spec()
    spec[where][0]["path"] = str(SYNTH_FIXTURE / "lsp") if where == "image_sources" else "/etc/passwd"
    body = assert_problem(post(offline_api, spec), 422, "path-outside-root")
    assert "absolute" in body["detail"] and body["reason"] == "absolute"


def test_absolute_output_is_refused(offline_api):
    body = assert_problem(post(offline_api, fixture_spec(output="/srv/out")), 422, "validation-error")
    assert body["errors"][0]["loc"] == ["body", "output"]


@pytest.mark.parametrize("field", ["mocap", "output"])
def test_dotdot_escape_is_refused(offline_api, field):
    spec = fixture_spec()
    if field == "mocap":
        spec["mocap_sources"][0]["path"] = "mocap/../../secret"
    else:
        spec["output"] = "runs/../../escaped"
    body = assert_problem(post(offline_api, spec), 422, "path-outside-root")
    assert "outside the configured root" in body["detail"]
    assert body["reason"] == "outside root"


def test_symlink_escaping_the_root_is_refused(offline_api):
    spec = fixture_spec(image_sources=[{"format": "lsp", "path": "escape"}])
    body = assert_problem(post(offline_api, spec), 422, "path-outside-root")
    assert body["path"] == "escape"


@pytest.mark.parametrize("where,fmt", [("mocap_sources", "fbx"), ("image_sources", "flic")])
def test_unknown_format_is_refused(offline_api, where, fmt):
    spec = fixture_spec()
    spec[where][0]["format"] = fmt
    body = assert_problem(post(offline_api, spec), 422, "validation-error")
    assert body["errors"][0]["loc"] == ["body", where, "0", "format"]
    assert "format" in body["detail"]


def test_zero_poses_is_refused(offline_api):
    body = assert_problem(post(offline_api, fixture_spec(num_poses=0)), 422, "validation-error")
    assert body["errors"][0]["loc"] == ["body", "num_poses"]


def test_poses_over_the_maximum_are_refused(offline_api):
    body = assert_problem(post(offline_api, fixture_spec(num_poses=1001)), 422, "invalid-spec")
    assert body["field"] == "num_poses" and "SYNTH_MAX_POSES" in body["detail"]


def test_too_many_shards_are_refused(offline_api):
    body = assert_problem(post(offline_api, fixture_spec(num_poses=100, views_per_pose=10, shard_size=10)),
                          422, "invalid-spec")
    assert body["field"] == "shard_size" and "SYNTH_MAX_CHUNKS" in body["detail"]


def test_overlong_path_is_refused(offline_api):
    spec = fixture_spec(mocap_sources=[{"format": "bvh", "path": "x" * 300}])
    body = assert_problem(post(offline_api, spec), 422, "path-outside-root")
    assert "longer than" in body["detail"]


def test_zero_shard_size_is_refused(offline_api):
    body = assert_problem(post(offline_api, fixture_spec(shard_size=0)), 422, "validation-error")
    assert body["errors"][0]["loc"] == ["body", "shard_size"]


def test_missing_source_at_submit_is_refused(offline_api):
    spec = fixture_spec(mocap_sources=[{"format": "h36m", "path": "h36m/S1.npz"}])
    body = assert_problem(post(offline_api, spec), 422, "source-not-found")
    assert body["path"] == "h36m/S1.npz"


@pytest.mark.parametrize("where,source", [("image_sources", {"format": "coco", "path": "lsp"}),
                                          ("image_sources", {"format": "lsp", "path": "mocap"}),
                                          ("mocap_sources", {"format": "h36m", "path": "mocap"}),
                                          ("mocap_sources", {"format": "bvh", "path": "lsp/joints.mat"})])
def test_source_of_the_wrong_format_is_refused_at_submit(offline_api, where, source):
    body = assert_problem(post(offline_api, fixture_spec(**{where: [source]})), 422, "source-not-found")
    assert body["path"] == source["path"] and f"not a {source['format']} source" in body["detail"]


def test_probes_answer_head(offline_api):
    assert httpx.head(f"{offline_api}/healthz", timeout=10).status_code == 200
    assert httpx.head(f"{offline_api}/readyz", timeout=10).status_code == 503  # no Redis behind it


@pytest.mark.parametrize("method", ["POST", "DELETE"])
@pytest.mark.parametrize("headers", [None, {"Authorization": "Bearer wrong"}, {"Authorization": "Basic eDp5"}],
                         ids=["no-token", "wrong-token", "not-bearer"])
def test_token_is_required(offline_api, method, headers):
    if method == "POST":
        r = post(offline_api, fixture_spec(), headers=headers)
    else:
        r = httpx.delete(f"{offline_api}/synthesize/{uuid.uuid4().hex}", headers=headers, timeout=10)
    assert_problem(r, 401, "not-authenticated")
    assert r.headers["www-authenticate"] == "Bearer"


def test_redis_down_gives_503_and_accepts_nothing(offline_api):
    body = assert_problem(post(offline_api, fixture_spec()), 503, "store-unavailable")
    assert "Redis" in body["detail"]
    assert_problem(httpx.get(f"{offline_api}/synthesize/{uuid.uuid4().hex}", timeout=10), 503, "store-unavailable")
    assert_problem(httpx.get(f"{offline_api}/readyz", timeout=10), 503, "store-unavailable")
    assert httpx.get(f"{offline_api}/healthz", timeout=10).json() == {"status": "ok"}


@pytest.fixture(scope="module")
def limits_api(tmp_path_factory):
    """A server with the default limits, a huge SYNTH_BYTES_PER_IMAGE and no Redis behind it."""
    tmp = tmp_path_factory.mktemp("limits")
    for name in ("mocap", "lsp"):
        shutil.copytree(SYNTH_FIXTURE / name, tmp / "data" / name)
    env = {"SYNTH_REDIS_URL": f"redis://127.0.0.1:{free_port()}/0", "SYNTH_DATA_ROOT": str(tmp / "data"),
           "SYNTH_OUTPUT_ROOT": str(tmp / "out"), "SYNTH_BYTES_PER_IMAGE": str(10**12)}
    with uvicorn_server(APP, env) as base:
        yield base


def test_total_images_over_the_cap_are_refused(limits_api):
    spec = fixture_spec(num_poses=200_000, views_per_pose=3600, shard_size=100_000)
    body = assert_problem(post(limits_api, spec, headers=None), 422, "invalid-spec")
    assert "SYNTH_MAX_TOTAL_IMAGES" in body["detail"] and "720000000" in body["detail"]
    assert (body["limit"], body["maximum"], body["value"]) == ("max_total_images", 10_000_000, 720_000_000)


def test_output_over_the_free_space_is_refused(limits_api):
    body = assert_problem(post(limits_api, fixture_spec(), headers=None), 422, "invalid-spec")
    assert body["limit"] == "free_space" and body["value"] == 20 * 10**12 > body["maximum"]
    assert "SYNTH_BYTES_PER_IMAGE" in body["detail"] and "free" in body["detail"]


def test_unknown_route_is_a_problem_too(offline_api):
    assert_problem(httpx.get(f"{offline_api}/nope", timeout=10), 404, "about:blank")


# --- with Redis ---------------------------------------------------------------------------------

@pytest.fixture
def api(synth_env):
    with uvicorn_server(APP, {**synth_env, "SYNTH_API_TOKEN": TOKEN}) as base:
        yield base


def test_unknown_job_is_404(api):
    job_id = uuid.uuid4().hex
    body = assert_problem(httpx.get(f"{api}/synthesize/{job_id}", timeout=10), 404, "job-not-found")
    assert body["job_id"] == job_id
    assert_problem(httpx.delete(f"{api}/synthesize/{job_id}", headers=AUTH, timeout=10), 404, "job-not-found")


def test_submit_with_token_is_accepted_and_listed(api):
    r = post(api, fixture_spec())
    assert r.status_code == 202, r.text
    body = r.json()
    assert r.headers["location"] == body["status_url"] == f"{api}/synthesize/{body['job_id']}"
    assert (body["state"], body["total_images"], body["num_chunks"]) == ("queued", 20, 3)
    status = httpx.get(body["status_url"], timeout=10).json()
    assert status["state"] == "queued"
    assert status["progress"] == {"done": 0, "total": 20, "chunks_done": 0, "chunks_total": 3}
    assert status["spec"]["views_per_pose"] == 5 and status["shards"] == [] and status["errors"] == []
    listed = httpx.get(f"{api}/synthesize", timeout=10).json()["jobs"]
    assert [j["job_id"] for j in listed] == [body["job_id"]]
    assert "synth_jobs_submitted_total 1.0" in httpx.get(f"{api}/metrics", timeout=10).text
    assert httpx.get(f"{api}/readyz", timeout=10).status_code == 200


def test_views_per_pose_defaults_to_the_papers_180(api):
    spec = fixture_spec(num_poses=1)
    del spec["views_per_pose"]
    body = post(api, spec).json()
    assert body["total_images"] == 180 and body["num_chunks"] == 23


def test_reusing_an_output_name_is_409(api):
    assert post(api, fixture_spec(output="same")).status_code == 202
    body = assert_problem(post(api, fixture_spec(output="same")), 409, "conflict")
    assert body["output"] == "same"


def test_cancel_drops_queued_chunks(api, work, settings):
    job_id = post(api, fixture_spec()).json()["job_id"]
    r = httpx.delete(f"{api}/synthesize/{job_id}", headers=AUTH, timeout=10)
    assert r.status_code == 202 and r.json()["state"] == "cancelled"
    assert work() is False  # nothing left to run
    status = httpx.get(f"{api}/synthesize/{job_id}", timeout=10).json()
    assert status["state"] == "cancelled" and status["shards"] == [] and status["manifest"] is None
    assert httpx.delete(f"{api}/synthesize/{job_id}", headers=AUTH, timeout=10).json()["state"] == "cancelled"
    assert "synth_jobs_cancelled_total 1.0" in httpx.get(f"{api}/metrics", timeout=10).text  # counted once


# --- end to end ---------------------------------------------------------------------------------

def run_job_over_http(api: str, spec: dict, work) -> dict:
    """Submit, work the queue in-process, poll GET until terminal; returns the final status."""
    r = post(api, spec)
    assert r.status_code == 202, r.text
    work()
    return wait_for(lambda: (s := httpx.get(r.headers["location"], timeout=10).json())["state"]
                    in ("finished", "failed") and s, 30, "job to end")


def check_finished_job(status: dict, output, promised: int) -> list[tuple[str, bytes, dict]]:
    assert status["state"] == "finished", status
    assert status["progress"]["done"] == status["progress"]["total"] == promised
    manifest = json.loads((output / "manifest.json").read_text())
    names = [s["name"] for s in manifest["shards"]]
    assert names == sorted(set(names)) == status["shards"] == [p.name for p in list_shards(output)]
    assert [s["sha256"] for s in manifest["shards"]] == [sha256_file(output / n) for n in names]
    assert manifest["counts"]["images"] == promised and manifest["spec"] == status["spec"]
    assert manifest["code_version"].startswith("0.")
    samples = read_samples(output, names)
    keys = [k for k, _, _ in samples]
    assert len(keys) == len(set(keys)) == promised
    for _, jpeg, label in samples:
        check_sample(jpeg, label)
    return samples


def test_end_to_end_on_the_fixture(api, work, settings):
    status = run_job_over_http(api, fixture_spec(), work)
    samples = check_finished_job(status, settings.output_root / "run-a", promised=20)
    assert [len(list(iter_shard(p))) for p in list_shards(settings.output_root / "run-a")] == [8, 8, 4]
    assert status["timings"]["started_at"] <= status["timings"]["ended_at"]
    assert {label["mocap"]["id"] for _, _, label in samples} <= {"mocap/walk"}


def test_same_spec_and_seed_give_identical_shards(api, work, settings):
    spec = {"num_poses": 2, "views_per_pose": 5, "shard_size": 4, "seed": 11}
    for output in ("det-1", "det-2"):
        run_job_over_http(api, fixture_spec(output=output, **spec), work)
    sums = [[sha256_file(p) for p in list_shards(settings.output_root / o)] for o in ("det-1", "det-2")]
    assert len(sums[0]) == 3 and sums[0] == sums[1]


@pytest.mark.slow
def test_end_to_end_on_shared_data(shared_data, synth_env, monkeypatch, work, settings):
    # ../shared/data is read-only and is its own data root here; outputs go to tmp as before.
    monkeypatch.setenv("SYNTH_DATA_ROOT", str(shared_data))
    get_settings.cache_clear()
    spec = fixture_spec(mocap_sources=[{"format": "bvh", "path": f"cmu/walk/{name}.bvh"}
                                       for name in ("02_01", "07_06", "08_01")],
                        image_sources=[{"format": "lsp", "path": "lspet"}],
                        num_poses=20, views_per_pose=10, shard_size=64, max_images=300, output="real")
    env = {**synth_env, "SYNTH_DATA_ROOT": str(shared_data), "SYNTH_API_TOKEN": TOKEN}
    with uvicorn_server(APP, env) as base:
        status = run_job_over_http(base, spec, work)
    check_finished_job(status, settings.output_root / "real", promised=200)


def test_api_without_roots_fails_at_start_up():
    env = {k: v for k, v in os.environ.items() if not k.startswith("SYNTH_")}
    r = subprocess.run([sys.executable, "-m", "uvicorn", APP, "--port", str(free_port())], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    assert "data_root" in r.stderr and "output_root" in r.stderr


def test_openapi_has_stable_operation_ids():
    ops = {op["operationId"] for path in app.openapi()["paths"].values() for op in path.values()}
    assert ops == {"submit_synthesis", "get_synthesis", "list_syntheses", "cancel_synthesis",
                   "healthz", "readyz", "metrics"}
