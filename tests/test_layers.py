"""The package's layout, read from its source: which room may import which, written once as a table.

A room is a package of ``cvfl`` (``cvfl.world``, ``cvfl.server``, …) or one of the
programs at its top (``cvfl.simulation``, ``cvfl.launch``, ``cvfl.api``). Every import
counts: at module level, inside functions, under ``TYPE_CHECKING``, and import paths
written as strings (``"package.module:name"``, and the argument of ``import_module``
or of a plug-in loader). A process that a program spawns (``launch`` starting
``cvfl-server``) is another process, not an import. The root ``cvfl/__init__.py``
(the version) may be read by any room and imports nothing.
"""

from __future__ import annotations

import ast
import re
import shutil
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "cvfl"

# room: the rooms it may import besides itself. Read bottom-up, it is the layout of docs/layout.md:
# the vocabulary, then the world, learning and the transport, the neutral round layer, the two ends of the
# network, the programs, and the command line on top.
BELOW_ROUNDS = {"core", "world", "learning"}
ALLOWED: dict[str, set[str]] = {
    "core": set(),
    "v1": set(),  # generated protobuf code
    "world": {"core"},
    "learning": {"core"},
    "transport": {"core", "v1"},
    "rounds": BELOW_ROUNDS,
    "server": BELOW_ROUNDS | {"transport", "v1", "rounds"},
    "vehicle": BELOW_ROUNDS | {"transport", "v1", "rounds"},
    "api": BELOW_ROUNDS | {"rounds", "server"},  # the server's names only when asked for (see cvfl/api.py)
    "simulation": BELOW_ROUNDS | {"rounds", "server", "vehicle"},
    "launch": {"core", "transport", "server"},
    "report": BELOW_ROUNDS,
    "view": BELOW_ROUNDS | {"report"},  # the live view: reads a run directory, draws on report's scene
    "experiments": BELOW_ROUNDS | {"server", "simulation", "report"},
    "bench": BELOW_ROUNDS
    | {"transport", "v1", "rounds", "server", "vehicle", "simulation", "launch", "experiments", "report", "view"},
    "cli": BELOW_ROUNDS
    | {"transport", "v1", "rounds", "server", "vehicle", "simulation", "launch"}
    | {"report", "view", "experiments", "bench"},
}
# outside cvfl.transport, the protobuf types (cvfl.v1) appear only at the wire's edge: the MEC's service, the
# vehicle's client and session with the MEC, a head's V2V service, and the bench that plays many sessions
WIRE_EDGE = {
    "cvfl.server.service",
    "cvfl.vehicle.client",
    "cvfl.vehicle.session",
    "cvfl.vehicle.v2v",
    "cvfl.bench.streams",
}
LOADERS = {"import_module", "__import__", "find_spec", "import_object", "build_plugin"}
IMPORT_PATH = re.compile(r"(cvfl(?:\.\w+)+):[\w.]+")
MAX_LINES = 500
# modules long because their topic is long (one dataclass tree, one gRPC servicer), and why; none past 650 lines
LONG_BY_TOPIC = {
    "cvfl.core.config": "the configuration tree: every section's typed fields, their defaults and their checks",
    "cvfl.server.service": "the MEC's one gRPC servicer and the fleet the engine drives through it",
}


def modules(package: Path = PACKAGE) -> dict[str, Path]:
    return {
        ".".join(p.relative_to(package.parent).with_suffix("").parts).removesuffix(".__init__"): p
        for p in package.rglob("*.py")
    }


MODULES = modules()


def imports(path: Path, known: dict[str, Path] = MODULES, *, top_level_only: bool = False) -> set[str]:
    """Return the cvfl modules ``path`` imports (a ``from package import name`` counts the submodule if there is
    one), also inside functions and as strings, unless ``top_level_only`` (what runs when the module loads)."""
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else ast.walk(tree)
    found = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == "cvfl"}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "cvfl":
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                found.add(sub if sub in known else node.module)
        elif (
            isinstance(node, ast.Constant) and isinstance(node.value, str) and (m := IMPORT_PATH.fullmatch(node.value))
        ):
            found.add(m.group(1))
        elif isinstance(node, ast.Call) and node.args and _called(node) in LOADERS:
            first = node.args[0]
            if isinstance(first, ast.Constant) and isinstance(first.value, str) and first.value.startswith("cvfl."):
                found.add(first.value.split(":")[0])
    return found


def _called(call: ast.Call) -> str:
    return call.func.attr if isinstance(call.func, ast.Attribute) else getattr(call.func, "id", "")


def room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "cvfl"


def violations(package: Path = PACKAGE) -> list[str]:
    """Return every import of ``package`` that the table does not allow, as 'module (room) imports module'."""
    known = modules(package)
    found = []
    for module, path in sorted(known.items()):
        here = room(module)
        for imported in sorted(imports(path, known)):
            there = room(imported)
            if there not in (here, "cvfl") and there not in ALLOWED.get(here, set()):
                found.append(f"{module} ({here}) imports {imported}")
    return found


def test_every_room_is_in_the_table():
    rooms = {room(m) for m in MODULES} - {"cvfl"}
    assert rooms == set(ALLOWED), (
        f"rooms without a row: {sorted(rooms - set(ALLOWED))}; rows without a room: {sorted(set(ALLOWED) - rooms)}"
    )


def test_every_room_has_a_docstring_saying_what_lives_there():
    for name in ALLOWED:
        init = PACKAGE / name / "__init__.py"
        path = init if init.is_file() else PACKAGE / f"{name}.py"
        docstring = ast.get_docstring(ast.parse(path.read_text()))
        assert docstring and len(docstring.split()) >= 12 and "TODO" not in docstring, f"{path} explains nothing"


def test_no_module_imports_outside_its_rooms_arrows():
    assert violations() == []


def test_protobuf_types_stay_at_the_wire_edge():
    speaking = {
        m for m, p in MODULES.items() if room(m) not in ("v1", "transport") and any(room(i) == "v1" for i in imports(p))
    }
    assert speaking == WIRE_EDGE


def first_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """Return a cycle of ``graph`` (node → the nodes it points to) as a path, or None when it has none."""
    state: dict[str, str] = {}

    def visit(node: str, path: list[str]) -> list[str] | None:
        state[node] = "open"
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state and (cycle := visit(nxt, [*path, nxt])):
                return cycle
        state[node] = "done"
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node, [node])):
            return cycle
    return None


def test_the_table_has_no_cycle():
    assert first_cycle(ALLOWED) is None
    assert first_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]  # the check sees one


def test_the_package_root_is_a_leaf():
    # every room may read cvfl.__version__, so the root imports nothing of cvfl
    assert imports(MODULES["cvfl"]) == set()


def test_there_is_no_import_cycle_between_modules():
    graph = {m: {i for i in imports(p, top_level_only=True) if i in MODULES and i != m} for m, p in MODULES.items()}
    assert first_cycle(graph) is None


def test_the_checker_sees_function_level_type_checking_and_string_imports(tmp_path):
    source = tmp_path / "bad.py"
    source.write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from cvfl.server import engine\n"
        "def f():\n    from cvfl.server.service import MecService\n    import cvfl.vehicle.agent\n"
        "BUILT_IN = {'x': 'cvfl.server.algorithms.cvfl:Cvfl'}\n"
        "def g():\n    return importlib.import_module('cvfl.server.outputs')\n"
        "log = logging.getLogger('cvfl.server')  # a logger's name is no import\n"
    )
    assert imports(source) == {
        "cvfl.server.engine",
        "cvfl.server.service",
        "cvfl.vehicle.agent",
        "cvfl.server.algorithms.cvfl",
        "cvfl.server.outputs",
    }


@pytest.mark.parametrize(
    "line",
    ["def f():\n    from cvfl.server.engine import RoundEngine\n", "LOADED = 'cvfl.server.algorithms.cvfl:Cvfl'\n"],
)
def test_a_server_import_added_to_the_vehicle_fails_the_check(tmp_path, line):
    copy = tmp_path / "cvfl"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__"))
    client = copy / "vehicle" / "client.py"
    client.write_text(client.read_text() + "\n\n" + line)
    assert [v for v in violations(copy) if v.startswith("cvfl.vehicle.client ")] == [
        f"cvfl.vehicle.client (vehicle) imports {'cvfl.server.engine' if 'engine' in line else 'cvfl.server.algorithms.cvfl'}"
    ]


@pytest.mark.parametrize("module", sorted(m for m in MODULES if not m.startswith("cvfl.v1")))
def test_no_module_is_over_500_lines_unless_its_topic_is_long(module):
    lines = len(MODULES[module].read_text().splitlines())
    cap = 650 if module in LONG_BY_TOPIC else MAX_LINES
    assert lines <= cap, f"{module} has {lines} lines: split it by topic"
