"""service.routers: routers are found, not listed; the multipart form of /v1/plan/form is derived from
PlanRequest, so a field added to the wire model is a form part with no other change."""

from __future__ import annotations

from typing import Any

from cape_client.wire import ActionBounds, Image, PlanRequest
from pydantic import Field

from service.routers import routers
from service.routers.plan import _FILES, _JSON_FIELDS, file_fields, form_schema, json_fields


class FuturePlanRequest(PlanRequest):
    """PlanRequest with fields a later version might add: a number, nested values and another image."""

    temperature: float | None = Field(None, description="a new scalar knob")
    waypoints: list[list[float]] | None = Field(None, description="a new nested value")
    limits: ActionBounds | None = None
    mask: Image | None = Field(None, description="a new optional image")


def test_routers_are_found_in_the_package_in_documentation_order():
    found = [(r.prefix, sorted(route.path for route in r.routes)) for r in routers()]  # type: ignore[attr-defined]
    assert found == [("/v1", ["/v1/plan", "/v1/plan/form"]),
                     ("/v1", ["/v1/encode", "/v1/predict", "/v1/retrieve"]),
                     ("/v1", ["/v1/info", "/v1/models"]), ("", ["/healthz", "/metrics", "/readyz"]),
                     ("", ["/v1/openpi"])]  # a websocket: under /v1, without the HTTP Bearer dependency


def test_the_plan_form_derives_files_and_json_text_from_plan_request():
    assert {"image", "goal"} == _FILES and {"warm_start", "prefix", "bounds"} == _JSON_FIELDS
    parts = form_schema(PlanRequest)["properties"]
    assert parts["image"]["description"] == "the current camera frame, a PNG or JPEG file"
    assert parts["horizon"]["type"] == "integer" and parts["horizon"]["minimum"] == 1


def test_a_new_plan_request_field_is_a_form_part_of_its_kind():
    form = form_schema(FuturePlanRequest)
    parts: dict[str, Any] = form["properties"]
    assert set(parts) == set(FuturePlanRequest.model_fields)  # fails if a field were left out of the form
    assert form["required"] == ["image", "goal"] and form["title"] == "FuturePlanForm"
    assert parts["temperature"]["type"] == "number"
    assert parts["mask"]["format"] == "binary" and parts["mask"]["description"].startswith("a new optional image")
    for nested in ("waypoints", "limits"):
        assert parts[nested]["type"] == "string" and parts[nested]["description"].startswith("JSON text")
    assert set(file_fields(FuturePlanRequest)) == {"image", "goal", "mask"}
    assert set(json_fields(FuturePlanRequest)) == {"warm_start", "prefix", "bounds", "waypoints", "limits"}
    assert "anyOf" not in str(parts)  # an unset part is absent, never null
