"""The planners package stays a set of peers: no private names imported across its modules,
no import cycle among them (deferred imports included), and the CLI offers exactly the
planners of the registry."""

from __future__ import annotations

import ast
from pathlib import Path

import macdec_dsl.planners as planners_pkg
from macdec_dsl.cli.solve import Algorithm
from macdec_dsl.planners.registry import PLANNERS
from macdec_dsl.solve import ALGORITHMS

PACKAGE = Path(planners_pkg.__file__).parent


def _imports() -> dict[str, list[tuple[str, list[str]]]]:
    """Per module of the package: (imported sibling module, names) for every relative import."""
    out: dict[str, list[tuple[str, list[str]]]] = {}
    for path in sorted(PACKAGE.glob("*.py")):
        tree = ast.parse(path.read_text())
        found = []
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
                found.append((node.module, [a.name for a in node.names]))
        out[path.stem] = found
    return out


def test_no_private_names_cross_planner_modules() -> None:
    private = [
        f"{mod} imports {name} from {src}"
        for mod, found in _imports().items()
        for src, names in found
        for name in names
        if name.startswith("_")
    ]
    assert private == []


def test_planner_modules_import_no_cycle() -> None:
    graph = {mod: {src for src, _ in found} for mod, found in _imports().items()}
    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(mod: str, path: list[str]) -> None:
        state[mod] = 1
        for nxt in sorted(graph.get(mod, ())):
            if state.get(nxt) == 1 and not cycle:
                cycle.extend([*path[path.index(nxt) :], nxt] if nxt in path else [mod, nxt])
            elif nxt not in state:
                visit(nxt, [*path, nxt])
        state[mod] = 2

    for mod in sorted(graph):
        if mod not in state:
            visit(mod, [mod])
    assert cycle == []


def test_the_cli_offers_the_registry() -> None:
    assert [a.value for a in Algorithm] == ["auto", *PLANNERS] == list(ALGORITHMS)
    assert {"o-mbdp", "o-dp", "g-dice"} <= set(PLANNERS)
