"""The OpenAPI document is usable by generators: one request content type per operation, the Bearer scheme
declared, only the errors a route can give, and an example for every answer (each a valid instance of its model).

tests/service/test_openapi_client.py generates a real client from it (slow)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from cape_client.wire import ErrorBody, PlanRequest

from service import create_app
from service.examples import RESPONSE_EXAMPLES
from tests.support.live import IsolatedSettings

BODY_STATUSES = {"400", "413", "422"}


def spec(checkpoint: Path, **settings: Any) -> dict[str, Any]:
    return create_app(IsolatedSettings(checkpoint=checkpoint, **settings)).openapi()


@pytest.fixture(scope="module")
def schema(tiny_checkpoint: Path) -> dict[str, Any]:
    return spec(tiny_checkpoint)


def operations(schema: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [(path, method, op) for path, ops in schema["paths"].items() for method, op in ops.items()]


def test_every_operation_has_one_request_content_type(schema):
    bodies = {(p, m): list(op["requestBody"]["content"]) for p, m, op in operations(schema) if "requestBody" in op}
    assert bodies[("/v1/plan", "post")] == ["application/json"]
    assert bodies[("/v1/plan/form", "post")] == ["multipart/form-data"]
    assert all(len(types) == 1 for types in bodies.values()), bodies
    assert {m for (_, m) in bodies} == {"post"}


def test_operation_ids_are_the_handler_names(schema):
    ids = {op["operationId"] for _, _, op in operations(schema)}
    assert {"plan", "plan_form", "encode", "predict", "retrieve", "info", "models", "healthz", "readyz",
            "metrics"} == ids


def test_bearer_scheme_declared_on_v1_routes_only_and_optional_on_an_open_server(schema, tiny_checkpoint):
    bearer = schema["components"]["securitySchemes"]["bearer"]
    assert (bearer["type"], bearer["scheme"]) == ("http", "bearer")
    for path, _, op in operations(schema):
        if path.startswith("/v1/"):
            assert op["security"] == [{"bearer": []}, {}], path
        else:
            assert "security" not in op, path
    locked = spec(tiny_checkpoint, api_keys=["k1"])
    assert all(op["security"] == [{"bearer": []}] for p, _, op in operations(locked) if p.startswith("/v1/"))


def test_get_routes_document_no_body_errors(schema):
    gets = {path: set(op["responses"]) for path, m, op in operations(schema) if m == "get"}
    assert gets and all(not codes & BODY_STATUSES for codes in gets.values()), gets
    assert gets["/v1/info"] == {"200", "401", "404", "503"}  # 404: ?model= names no served model
    assert gets["/healthz"] == {"200"} and gets["/readyz"] == {"200", "503"}


def test_post_routes_document_their_errors(schema):
    posts = {path: set(op["responses"]) for path, m, op in operations(schema) if m == "post"}
    for path, codes in posts.items():
        assert {"200", "401", "404", "503", "504"} | BODY_STATUSES <= codes, path  # 404: unknown `model`
        assert ("415" in codes) == path.startswith("/v1/plan"), path  # only the hand-parsed bodies answer 415


def test_framework_errors_are_reusable_responses_with_the_error_body(schema):
    responses = schema["components"]["responses"]
    for name, code in (("NotFound", "not_found"), ("MethodNotAllowed", "method_not_allowed")):
        media = responses[name]["content"]["application/json"]
        assert media["schema"] == {"$ref": "#/components/schemas/ErrorBody"}
        assert ErrorBody.model_validate(media["example"]).error.code == code


def test_every_answer_has_an_example_valid_for_its_model(schema):
    models = {f"#/components/schemas/{m.__name__}": m for m in (*RESPONSE_EXAMPLES, ErrorBody)}
    checked = 0
    for path, method, op in operations(schema):
        for status, answer in op["responses"].items():
            media = next(iter(answer.get("content", {}).values()), None)
            assert media is not None and "example" in media, (path, method, status)
            if ref := media["schema"].get("$ref"):  # /metrics is plain text
                models[ref].model_validate(media["example"])
                checked += 1
    assert checked > 40


@pytest.mark.parametrize("model", RESPONSE_EXAMPLES, ids=lambda m: m.__name__)
def test_response_examples_are_instances_of_their_model(schema, model):
    example = RESPONSE_EXAMPLES[model]
    assert set(example) <= set(model.model_fields), "an example field the model does not have"
    model.model_validate(example)
    assert schema["components"]["schemas"][model.__name__]["examples"] == [example]


def test_json_request_bodies_have_examples(schema):
    schemas = schema["components"]["schemas"]
    for path, _, op in operations(schema):
        media = op.get("requestBody", {}).get("content", {}).get("application/json")
        if media:
            name = media["schema"]["$ref"].rsplit("/", 1)[1]
            assert schemas[name]["examples"], path


def test_plan_form_has_every_plan_request_field_with_the_images_as_files(schema):
    form = schema["components"]["schemas"]["PlanForm"]
    assert set(form["properties"]) == set(PlanRequest.model_fields)
    assert form["required"] == ["image", "goal"]
    assert form["properties"]["image"]["format"] == form["properties"]["goal"]["format"] == "binary"
    assert form["properties"]["space"]["enum"] == ["latent", "projected", "state", "dynamics", "keypoints", "pixels"]
    assert "anyOf" not in str(form["properties"])  # an unset part is absent, never null


@pytest.mark.integration
def test_documented_errors_are_what_the_server_answers(server):
    for method, path, status, code in (("GET", "/v1/plan", 405, "method_not_allowed"),
                                       ("GET", "/v1/nothing-here", 404, "not_found"),
                                       ("POST", "/v1/plan/form", 415, "unsupported_media_type")):
        r = server.client.request(method, path, json={"image": "x", "goal": "x"} if method == "POST" else None)
        assert r.status_code == status, (path, r.text)
        assert ErrorBody.model_validate(r.json()).error.code == code
    assert server.client.get("/openapi.json").json()["paths"].keys() == spec(
        server.app.state.settings.checkpoint)["paths"].keys()
    assert server.client.get("/docs").status_code == 200
