"""The package's layers, read from its source: common → rounds → server | vehicle → the programs.

``cvfl.common`` (with the generated ``cvfl.v1`` stubs) imports nothing above it;
``cvfl.rounds``, the neutral layer, only ``cvfl.common``; ``cvfl.server`` and
``cvfl.vehicle`` import those two and never each other. The programs on top
(``cvfl.cli``, ``cvfl.simulation``, ``cvfl.launch``, reports, benches) may import
anything. Every import counts, also those inside functions.
"""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "cvfl"
ALLOWED = {
    "common": {"common", "v1"},
    "v1": {"v1"},
    "rounds": {"common", "v1", "rounds"},
    "server": {"common", "v1", "rounds", "server"},
    "vehicle": {"common", "v1", "rounds", "vehicle"},
}
MAX_LINES = 500


def _modules() -> dict[str, Path]:
    return {".".join(p.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__"): p
            for p in PACKAGE.rglob("*.py")}


MODULES = _modules()


def _imports(path: Path, *, top_level_only: bool = False) -> set[str]:
    """Return the cvfl modules ``path`` imports (a ``from package import name`` counts the submodule if there is one)."""
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else ast.walk(tree)
    found = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("cvfl")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("cvfl"):
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                found.add(sub if sub in MODULES else node.module)
    return found


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in ALLOWED else None


@pytest.mark.parametrize("module", sorted(m for m in MODULES if _layer(m)))
def test_no_module_imports_above_its_layer(module):
    layer = _layer(module)
    upward = sorted(m for m in _imports(MODULES[module]) if _layer(m) not in ALLOWED[layer] and m != "cvfl")
    assert not upward, f"{module} ({layer}) imports {upward}"


def test_the_package_root_is_a_leaf():
    # every layer may read cvfl.__version__, so the root imports nothing of cvfl
    assert _imports(MODULES["cvfl"]) == set()


def test_there_is_no_import_cycle():
    graph = {m: {i for i in _imports(p, top_level_only=True) if i in MODULES and i != m} for m, p in MODULES.items()}
    state: dict[str, str] = {}

    def visit(module: str, path: list[str]) -> None:
        state[module] = "open"
        for nxt in sorted(graph[module]):
            if state.get(nxt) == "open":
                raise AssertionError(f"import cycle: {' → '.join(path[path.index(nxt):] + [nxt]) if nxt in path else nxt}")
            if nxt not in state:
                visit(nxt, path + [nxt])
        state[module] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])


def test_the_checker_sees_an_upward_import(tmp_path):
    # the walk must notice a function-level import of the server from the vehicle layer
    source = tmp_path / "bad.py"
    source.write_text("def f():\n    from cvfl.server.engine import RoundEngine\n    import cvfl.vehicle.agent\n")
    assert _imports(source) == {"cvfl.server.engine", "cvfl.vehicle.agent"}


@pytest.mark.parametrize("module", sorted(m for m in MODULES if not m.startswith("cvfl.v1")))
def test_no_module_is_over_500_lines(module):
    lines = len(MODULES[module].read_text().splitlines())
    assert lines <= MAX_LINES, f"{module} has {lines} lines: split it by job"
