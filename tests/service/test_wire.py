"""The wire contract lives in cape-client, which must never import torch or cape."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from cape_client import PlanRequest, PlanResponse
from pydantic import ValidationError

CLIENT = Path(__file__).resolve().parents[2] / "clients" / "python"


def test_client_package_imports_without_torch():
    code = "import sys, cape_client, cape_client.wire; assert not {'torch', 'cape'} & set(sys.modules), sys.modules"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False, cwd="/")
    assert done.returncode == 0, done.stderr


def test_client_dependencies_are_light():
    deps = tomllib.loads((CLIENT / "pyproject.toml").read_text())["project"]["dependencies"]
    names = {d.split(">")[0].split("=")[0].split("<")[0].strip() for d in deps}
    assert names == {"httpx", "numpy", "pillow", "pydantic"}


def test_contract_field_names():
    assert {"image", "goal", "horizon", "samples", "iterations", "elites", "steps", "seed", "warm_start",
            "bounds"} <= set(PlanRequest.model_fields)
    assert {"actions", "plan", "cost", "costs", "timing_ms"} <= set(PlanResponse.model_fields)


def test_requests_forbid_unknown_fields_answers_tolerate_them():
    with pytest.raises(ValidationError):
        PlanRequest(image="a", goal="b", horizn=3)
    answer = PlanResponse.model_validate({"actions": [], "plan": [], "cost": 0.0, "costs": [], "timing_ms": {},
                                          "added_by_a_newer_server": 1})
    assert answer.cost == 0.0


def test_nan_is_rejected_by_the_model():
    with pytest.raises(ValidationError):
        PlanRequest(image="a", goal="b", warm_start=[[float("nan"), 0.0]])


def test_wire_cost_spaces_are_the_planners() -> None:
    """The client's CostSpace literal and the planner's registry name the same spaces."""
    from typing import get_args

    from cape_client.wire import CostSpace

    from cape.plan.cem import COST_SPACES

    assert set(get_args(CostSpace)) == set(COST_SPACES)


def test_info_sub_objects_are_the_settings_of_their_names():
    """/v1/info's limits and batching are read from the settings by field name, with the settings' own types
    (an int setting stays an int on the wire)."""
    from cape_client.wire import Batching, ServerLimits

    from service.settings import Settings

    for model in (ServerLimits, Batching):
        for name, field in model.model_fields.items():
            assert Settings.model_fields[name].annotation is field.annotation, (model.__name__, name)
