"""The shared HTTP layer: problem bodies, the handler registry and the metrics middleware, on a small app."""

from __future__ import annotations

from contextlib import asynccontextmanager

import pytest
from fastapi import APIRouter, Query
from fastapi.testclient import TestClient
from pydantic_settings import BaseSettings

from services.common.app import VERSION, build_app
from services.common.metrics import HttpMetrics
from services.common.problems import (Answer, ProblemCatalog, RequestProblem, domain_mapper, problem_responses,
                                      type_uri)
from shared.errors import DataSourceError, InvalidInputError, PoseError

CATALOG = ProblemCatalog({"bad-thing": (422, "Bad thing"), "gone": (410, "Gone for good"),
                          "invalid": (422, "Invalid request"), "internal": (500, "Internal error"),
                          "teapot": (418, "A teapot")},
                         invalid_request="invalid", internal="internal")


class ToySettings(BaseSettings):
    name: str = "toy"


router = APIRouter()


@router.get("/thing/{n}")
def thing(n: int, k: int = Query(1, le=3)) -> dict:
    if n == 1:
        raise InvalidInputError("n is one", field="n", detail="not me", type="nor me")
    if n == 2:
        raise DataSourceError("here.txt", "missing")
    if n == 3:
        raise RequestProblem("teapot", "short and stout", headers={"X-Tea": "yes"}, spout=1)
    if n == 4:
        raise RuntimeError("boom")
    if n == 5:
        raise KeyError("mapped by the service")
    return {"n": n, "k": k}


@asynccontextmanager
async def nothing(app):
    yield


def make_client(reason_member: bool = False) -> TestClient:
    catalog = ProblemCatalog(CATALOG.reasons, "invalid", "internal", reason_member)
    mappers = [(PoseError, domain_mapper([(InvalidInputError, "bad-thing"), (PoseError, "gone")], catalog)),
               (KeyError, lambda e: Answer("gone", "the service's own mapper", {"key": str(e)}))]
    app = build_app(title="toy", description="", router=router, metrics=HttpMetrics("toy"), settings=None,
                    get_settings=ToySettings, lifespan=nothing, catalog=catalog, mappers=mappers)
    return TestClient(app, raise_server_exceptions=False)


def test_type_uris_are_tag_urns_or_about_blank() -> None:
    assert type_uri("upload-too-large") == "urn:mocap-synth:problem:upload-too-large"
    assert type_uri(None) == "about:blank"


def test_a_domain_error_answers_its_slug_with_its_fields_but_never_over_the_core_members() -> None:
    with make_client() as client:
        r = client.get("/thing/1")
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
    assert r.json() == {"field": "n", "type": "urn:mocap-synth:problem:bad-thing", "title": "Bad thing",
                        "status": 422, "detail": "n is one", "instance": "/thing/1"}


def test_the_first_matching_class_of_the_table_decides() -> None:
    with make_client() as client:
        body = client.get("/thing/2").json()
    assert body["type"].endswith(":gone") and body["status"] == 410 and body["path"] == "here.txt"


def test_request_problems_carry_their_headers_and_the_reason_member_is_the_snake_slug() -> None:
    with make_client(reason_member=True) as client:
        r = client.get("/thing/3")
    assert r.status_code == 418 and r.headers["x-tea"] == "yes"
    assert r.json()["reason"] == "teapot" and r.json()["spout"] == 1
    with make_client(reason_member=True) as client:
        assert client.get("/thing/1").json()["reason"] == "bad_thing"


def test_validation_errors_bare_http_errors_unexpected_ones_and_service_mappers() -> None:
    with make_client() as client:
        invalid = client.get("/thing/0", params={"k": 9})
        missing = client.get("/nowhere")
        boom = client.get("/thing/4")
        mapped = client.get("/thing/5")
    assert invalid.status_code == 422 and invalid.json()["type"].endswith(":invalid")
    assert invalid.json()["errors"][0]["loc"] == ["query", "k"]
    assert missing.status_code == 404 and missing.json()["type"] == "about:blank"
    assert missing.json()["title"] == "Not Found"
    assert boom.status_code == 500 and boom.json()["type"].endswith(":internal")
    assert mapped.status_code == 410 and mapped.json()["key"] == "'mapped by the service'"


def test_the_app_reports_the_one_version_and_reads_its_settings_at_start_up() -> None:
    client = make_client()
    assert not hasattr(client.app.state, "settings")
    with client:
        assert client.app.state.settings.name == "toy"
    assert client.app.openapi()["info"]["version"] == VERSION
    assert "Problem" in client.app.openapi()["components"]["schemas"]


def test_the_middleware_counts_answers_by_route_template() -> None:
    with make_client() as client:
        client.get("/thing/0")
        client.get("/thing/6")
        client.get("/thing/1")
        text = client.get("/metrics-absent").text and client.app.state.metrics.response().body.decode()
    assert 'toy_requests_total{method="GET",route="/thing/{n}",status="200"} 2.0' in text
    assert 'toy_errors_total{route="/thing/{n}",status="422"} 1.0' in text
    assert 'toy_errors_total{route="unmatched",status="404"} 1.0' in text
    assert 'toy_request_duration_seconds_count{route="/thing/{n}"} 3.0' in text


@pytest.mark.parametrize(("statuses", "examples", "keys"), [
    ((404,), None, ["404"]),
    ((), {422: [CATALOG.example("bad-thing", "d", "/x")]}, ["422"]),
])
def test_problem_responses_refer_to_the_schema(statuses, examples, keys) -> None:
    out = problem_responses(*statuses, examples=examples)
    assert [str(s) for s in out] == keys
    content = next(iter(out.values()))["content"]["application/problem+json"]
    assert content["schema"] == {"$ref": "#/components/schemas/Problem"}
    if examples:
        assert content["examples"]["bad-thing"]["value"]["instance"] == "/x"
