"""The committed OpenAPI documents (openapi/*.json) match the code, and keep stable operation ids."""

from __future__ import annotations

import json

import pytest

from scripts.gen_openapi import APPS, OPENAPI_DIR, render_openapi


@pytest.mark.parametrize("name", sorted(APPS))
def test_committed_openapi_matches_the_code(name: str) -> None:
    path = OPENAPI_DIR / f"{name}.json"
    assert path.is_file(), f"{path} is missing: run python -m scripts.gen_openapi"
    assert path.read_text() == render_openapi(APPS[name]), (
        f"{path} drifts from the code: run python -m scripts.gen_openapi and commit the result")


def test_infer_operation_ids_are_stable() -> None:
    spec = json.loads(render_openapi(APPS["infer"]))
    ids = {op["operationId"]: (method.upper(), path)
           for path, item in spec["paths"].items() for method, op in item.items()}
    assert ids == {
        "estimate": ("POST", "/estimate"), "estimate_render": ("POST", "/estimate/render"),
        "healthz": ("GET", "/healthz"), "readyz": ("GET", "/readyz"), "model_card": ("GET", "/model"),
        "metrics": ("GET", "/metrics"),
    }


def test_infer_documents_its_problem_statuses_and_a_real_example() -> None:
    spec = json.loads(render_openapi(APPS["infer"]))
    for path in ("/estimate", "/estimate/render"):
        responses = spec["paths"][path]["post"]["responses"]
        assert {"200", "413", "415", "422"} <= set(responses)
        for status in ("413", "415", "422"):
            assert list(responses[status]["content"]) == ["application/problem+json"]
    example = spec["paths"]["/estimate"]["post"]["responses"]["200"]["content"]["application/json"]["example"]
    assert len(example["hypotheses"]) == 2 and example["units"]["pose_2d"] == "px, input image"
    assert "Problem" in spec["components"]["schemas"]
