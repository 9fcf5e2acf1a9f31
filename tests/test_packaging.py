"""pyproject.toml: `pip install '.[serve]'` alone is a working server, so the `cape` distribution carries the
client package (`cape_client`, from clients/python) that the server imports, and the simulator wrappers
(`cape_sims`, from sims) that its environments step, with those packages' dependencies.

The wheel is built from a copy of the sources (pip would leave build/ in the tree), offline: no index, the
build backend of this environment.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "README.md", "cape", "service", "clients/python", "sims")


def _names(requirements: list[str]) -> set[str]:
    """PEP 508 requirement strings -> their distribution names."""
    return {re.split(r"[\s;\[<>=!~@]", r, maxsplit=1)[0].lower() for r in requirements}


@pytest.mark.parametrize("folder", ["clients/python", "sims"])
def test_cape_depends_on_what_its_carried_packages_need(folder: str):
    cape = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    carried = tomllib.loads((ROOT / folder / "pyproject.toml").read_text())["project"]
    assert _names(carried["dependencies"]) <= _names(cape["dependencies"])
    extras = [r for reqs in cape["optional-dependencies"].values() for r in reqs]
    assert carried["name"] not in _names(cape["dependencies"]) | _names(extras)  # not on an index: carried instead
    for reqs in carried.get("optional-dependencies", {}).values():  # the simulators: the same pins as cape's extras
        assert set(reqs) <= set(extras), reqs


@pytest.mark.integration
def test_the_wheel_holds_the_server_and_the_client_package(tmp_path: Path):
    src = tmp_path / "src"
    (src / "clients").mkdir(parents=True)
    for name in SOURCES:
        if (ROOT / name).is_dir():
            skip = shutil.ignore_patterns("*.egg-info", "build", "__pycache__")
            shutil.copytree(ROOT / name, src / name, ignore=skip)
        else:
            shutil.copy(ROOT / name, src / name)
    done = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                           "--no-index", "-w", str(tmp_path / "dist"), str(src)],
                          capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    [wheel] = (tmp_path / "dist").glob("cape-*.whl")
    files = set(zipfile.ZipFile(wheel).namelist())
    for path in ("cape_client/wire.py", "cape_client/client.py", "service/app.py", "service/routers/plan.py",
                 "cape/assets/pusht_pixels.safetensors", "cape_sims/pusht.py", "cape_sims/metaworld.py",
                 "cape/envs/pusht/env.py"):
        assert path in files, path
    assert not any(f.startswith(("tests/", "clients/", "sims/", "checkpoints/")) for f in files)
