"""CAPE_CHECKPOINTS: parsing, names, the one-model shorthand, and the refusals (each with its fix)."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from cape import ARM_CHECKPOINT, BUNDLED_MODELS, PUSHT_CHECKPOINT
from service import Settings
from service.settings import DEFAULT_MODEL_NAME


def test_a_list_of_named_checkpoints_in_order(monkeypatch):
    monkeypatch.setenv("CAPE_CHECKPOINTS", " pusht=/m/a.safetensors , arm_v2=/m/b.safetensors,")
    assert Settings().model_paths == {"pusht": Path("/m/a.safetensors"), "arm_v2": Path("/m/b.safetensors")}
    assert list(Settings(checkpoints="b=x,a=y").model_paths) == ["b", "a"]  # the first is the default


def test_one_checkpoint_is_the_model_default_and_nothing_set_is_the_bundled_list(monkeypatch):
    monkeypatch.setenv("CAPE_CHECKPOINT", "/m/mine.safetensors")
    assert Settings().model_paths == {DEFAULT_MODEL_NAME: Path("/m/mine.safetensors")}
    monkeypatch.delenv("CAPE_CHECKPOINT")
    assert Settings().model_paths == BUNDLED_MODELS
    assert BUNDLED_MODELS == {"pusht": PUSHT_CHECKPOINT, "arm": ARM_CHECKPOINT}  # PushT's is the default
    assert all(path.is_file() for path in BUNDLED_MODELS.values())  # no default names a missing file


def test_for_model_is_a_one_model_settings_of_that_checkpoint():
    s = Settings(checkpoints="pusht=a.safetensors,arm=b.safetensors", max_batch=3)
    arm = s.for_model("arm")
    assert (arm.checkpoint, arm.checkpoints, arm.max_batch) == (Path("b.safetensors"), {}, 3)


@pytest.mark.parametrize(("value", "says"), [
    ("pusht=a,pusht=b", "names 'pusht' twice"),
    ("pusht", "entry 'pusht' is not NAME=PATH"),
    ("pusht=", "entry 'pusht=' is not NAME=PATH"),
    ("my model=a", "'my model' is not a short identifier"),
    ("-x=a", "'-x' is not a short identifier"),
    ("a" * 33 + "=a", "is not a short identifier"),
    (" , ", "names no model"),
])
def test_bad_lists_are_refused_with_a_fix(value, says):
    with pytest.raises(ValidationError) as err:
        Settings(checkpoints=value)
    assert says in str(err.value) and "fix:" in str(err.value)


def test_names_given_as_a_mapping_are_checked_too():
    with pytest.raises(ValidationError, match="not a short identifier"):
        Settings(checkpoints={"a/b": "x.safetensors"})


def test_both_variables_set_is_refused(monkeypatch):
    monkeypatch.setenv("CAPE_CHECKPOINTS", "pusht=a.safetensors")
    monkeypatch.setenv("CAPE_CHECKPOINT", "b.safetensors")
    with pytest.raises(ValidationError, match=r"both set .*fix: unset CAPE_CHECKPOINT"):
        Settings()


def test_cape_serve_names_the_missing_file_of_a_list(monkeypatch, capsys, tmp_path):
    from cape.cli import main

    monkeypatch.setenv("CAPE_CHECKPOINTS", f"pusht={PUSHT_CHECKPOINT},arm={tmp_path / 'arm.safetensors'}")
    assert main(["serve"]) == 2
    err = capsys.readouterr().err
    assert "arm.safetensors does not exist" in err and "CAPE_CHECKPOINTS entry for 'arm'" in err
    monkeypatch.setenv("CAPE_CHECKPOINTS", "pusht=a,pusht=b")
    assert main(["serve"]) == 2
    assert "CAPE_CHECKPOINTS names 'pusht' twice" in capsys.readouterr().err
