"""A command whose extra is missing prints one line naming the extra and how to install it, and exits 2.

The commands run in a subprocess whose `sys.meta_path` refuses the extra's modules, as an environment
without the extra would (`scripts/serve` installs only the `serve` extra).
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path

import pytest

from cape.cli import main
from cape.extras import EXTRAS, MissingExtraError, missing_extra, require_extras
from tests.cape.train.conftest import dot_dataset

ROOT = Path(__file__).resolve().parents[3]
BLOCKED_RUN = """
import importlib.abc, sys
blocked = set(sys.argv[1].split(","))

class Refuse(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split(".")[0] in blocked:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None

sys.meta_path.insert(0, Refuse())
from cape.cli import main
sys.exit(main(sys.argv[2:]))
"""


def run_without(modules: str, *argv: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", BLOCKED_RUN, modules, *argv], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120, check=False)


def assert_one_line_naming(proc: subprocess.CompletedProcess[str], command: str, extra: str) -> None:
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"{command}: error: this needs the `{extra}` extra")
    assert f"`scripts/setup {extra}`" in lines[0] and f"`pip install -e '.[{extra}]'`" in lines[0]


@pytest.mark.parametrize(("argv", "extra"), [
    (["data", "pusht", "--episodes", "2", "--workers", "2"], "sim"),
    (["eval", "mpc", "--episodes", "1", "--threads", "1"], "sim"),
    (["eval", "ranking", "--episodes", "1"], "sim"),
    (["eval", "retrieval", "--episodes", "1"], "sim"),  # generates its episodes without --data
])
def test_sim_commands_name_the_sim_extra(argv: list[str], extra: str, tmp_path: Path) -> None:
    if argv[:2] == ["data", "pusht"]:
        argv = [*argv, "--out", str(tmp_path / "p.safetensors")]
    proc = run_without("gym_pusht", *argv)
    assert_one_line_naming(proc, "cape " + " ".join(argv[:2]), extra)
    assert not (tmp_path / "p.safetensors").exists()


@pytest.mark.parametrize("argv", [["data", "metaworld-push"], ["data", "metaworld", "--task", "reach-v3"]])
def test_arm_commands_name_the_arm_extra(argv: list[str], tmp_path: Path) -> None:
    proc = run_without("metaworld", *argv, "--episodes", "2", "--out", str(tmp_path / "a.safetensors"))
    assert_one_line_naming(proc, "cape " + " ".join(argv[:2]), "arm")
    assert not (tmp_path / "a.safetensors").exists()


def test_lerobot_import_names_the_data_extra(tmp_path: Path) -> None:
    proc = run_without("pyarrow,av", "data", "lerobot", str(tmp_path), "--out", str(tmp_path / "x.safetensors"))
    assert_one_line_naming(proc, "cape data lerobot", "data")


def test_an_import_that_fails_inside_a_command_names_its_extra(tmp_path: Path) -> None:
    """The paper preset's DINOv2 encoder imports transformers when the model is built, not up front."""
    data = dot_dataset(tmp_path / "dot.safetensors", episodes=4, length=6)
    proc = run_without("transformers", "train", "--preset", "paper", "--data", str(data), "--out",
                       str(tmp_path / "run"), "--steps", "1", "--no-pretrained", "--threads", "1")
    assert_one_line_naming(proc, "cape train", "dinov2")


def test_extras_are_pyprojects() -> None:
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert set(EXTRAS) == set(extras) - {"dev"}


def test_require_extras_passes_when_installed_and_names_the_first_missing_module(monkeypatch) -> None:
    pytest.importorskip("gym_pusht")
    require_extras("sim")
    monkeypatch.setitem(EXTRAS, "sim", ("gym_pusht", "no_such_module_cape_test"))
    with pytest.raises(MissingExtraError, match="no_such_module_cape_test") as info:
        require_extras("sim")
    assert info.value.extra == "sim"


def raising(exc: Exception) -> Callable[..., None]:
    def fail(*args: object, **kwargs: object) -> None:
        raise exc

    return fail


def test_a_worker_error_maps_to_its_extra(monkeypatch, tmp_path: Path, capsys) -> None:
    """A pool re-raises a worker's exception in the parent after pickling it: the module name survives, and
    the command still ends in the one line."""
    pytest.importorskip("gym_pusht")  # the up-front check passes; the worker is what fails
    exc = pickle.loads(pickle.dumps(ModuleNotFoundError("No module named 'pymunk'", name="pymunk")))
    monkeypatch.setattr("cape.envs.recording.generate_dataset", raising(exc))
    assert main(["data", "pusht", "--out", str(tmp_path / "p.safetensors")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "needs the `sim` extra (module 'pymunk'" in err
    assert missing_extra(ModuleNotFoundError("No module named 'numpyy'", name="numpyy")) is None
    monkeypatch.setattr("cape.envs.recording.generate_dataset", raising(ModuleNotFoundError("numpyy", name="numpyy")))
    with pytest.raises(ModuleNotFoundError, match="numpyy"):  # not an extra's module: a real bug, not hidden
        main(["data", "pusht", "--out", str(tmp_path / "p.safetensors")])
