"""The robot-side SDK holds no simulator: no module of cape_client imports one (they live in cape_sims, which
cape and the runners share), so `pip install ./clients/python` stays httpx, numpy, pillow and pydantic."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SIMULATORS = {"gym_pusht", "gymnasium", "pymunk", "pygame", "metaworld", "mujoco", "cape_sims"}


def imported_roots(path: Path) -> set[str]:
    """The top-level packages `path` imports anywhere (lazy imports inside functions included)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module.split(".")[0])
    return out


def test_the_sdk_imports_no_simulator() -> None:
    modules = sorted((ROOT / "clients/python/cape_client").rglob("*.py"))
    assert len(modules) > 5  # the package is read
    found = {m.name: imported_roots(m) & SIMULATORS for m in modules}
    assert not any(found.values()), {k: v for k, v in found.items() if v}


def test_the_simulator_wrappers_need_no_torch_and_no_cape() -> None:
    for module in sorted((ROOT / "sims/cape_sims").glob("*.py")):
        assert not imported_roots(module) & {"torch", "cape", "cape_client"}, module.name
