"""No import cycles inside `cape`: the module-level imports between its modules form a DAG, those under
`TYPE_CHECKING` counted too (a circle there is a circle in the design, even if it never runs).

Read from the source (no module is imported). An import inside a function runs later, as a lazy import for
start-up time, and is not counted.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "cape"


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in PACKAGE.rglob("*.py")}


def _top_level_imports(tree: ast.Module) -> list[ast.Import | ast.ImportFrom]:
    """The imports at module level, or in its try/if blocks (`if TYPE_CHECKING:` included)."""
    out, todo = [], list(tree.body)
    while todo:
        node = todo.pop()
        if isinstance(node, ast.Import | ast.ImportFrom):
            out.append(node)
        elif isinstance(node, ast.If):
            todo += node.body + node.orelse
        elif isinstance(node, ast.Try):
            todo += node.body + node.orelse + node.finalbody + [s for h in node.handlers for s in h.body]
    return out


def imported(name: str) -> set[str]:
    """The cape modules `name` imports at module level (a `from pkg import sub` names the submodule too)."""
    tree = ast.parse(MODULES[name].read_text())
    out: set[str] = set()
    for node in _top_level_imports(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif node.module is not None and node.level == 0:
            out |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    return {m for m in out if m in MODULES and m != name}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of `graph` as a path of module names, or None (iterative depth-first search)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    for root in sorted(graph):
        if root in state:
            continue
        path, stack = [root], [iter(sorted(graph[root]))]
        state[root] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return [*path[path.index(nxt):], nxt]
            elif nxt not in state:
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph[nxt])))
    return None


def test_find_cycle_finds_one() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_cape_has_no_import_cycle() -> None:
    graph = {name: imported(name) for name in MODULES}
    assert "cape.eval.mpc" in graph and "cape.envs" in graph["cape.eval.mpc"]  # the graph is read
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph) or [])


# The packages and top-level modules of `cape`, lowest first: a module imports only from its own layer or
# the ones before it (docs/design.md §1). Environments sit above the model and below what runs them.
LAYERS = (
    {"errors", "atomic", "bounds", "device", "dtype", "extras", "images", "progress", "threads", "allocator",
     "plugins", "config", "encoders", "heads", "inverse", "keypoints", "loss", "fused", "blocks"},
    {"data", "contract", "state"},
    {"dynamics"},
    {"model"},
    {"checkpoint", "cape", "compiled"},  # "cape": the package's own __init__ (the bundled models, the public names)
    {"plan"},
    {"envs"},
    {"eval"},
    {"train"},  # validates with eval's retrieval metric
    {"bench"},
    {"cli"},
)


def layer_of(module: str) -> int:
    """`cape.envs.pusht.env` -> the layer of `envs`."""
    part = module.split(".")[1] if "." in module else "cape"
    return next(i for i, names in enumerate(LAYERS) if part in names)


def test_every_module_is_in_a_layer() -> None:
    missing = sorted({m.split(".")[1] for m in MODULES if "." in m} - set().union(*LAYERS))
    assert not missing, f"add {missing} to LAYERS (in the layer of what it imports, below what imports it)"


def test_no_import_points_upward() -> None:
    upward = [f"{a} -> {b}" for a in sorted(MODULES) for b in sorted(imported(a)) if layer_of(b) > layer_of(a)]
    assert not upward, "imports from a higher layer: " + "; ".join(upward)
