"""The direction of imports between macdec_dsl's stages, checked on the source of every module
(function-level imports included, so a lazy import counts as much as a top-level one).

Stages (docs/architecture.md), each importing only itself and the stages before it: the base
(errors, spans, the cache folder, packaged resources); the front end (text to AST); the IR
(the compiled model and its schema); the compiler (AST to IR, the checks); the runtime (the
compiled model run: engine, simulation, exact evaluation, policies, backends); the planners;
the outputs (controllers, pictures); the entry points (CLI, pipeline, importers). The front
end and the IR never import the compiler or later stages, the runtime never imports the front
end or the compiler, and only ``__main__`` imports the CLI.

The couplings that break a rule today are listed in ``KNOWN`` (issue 22 removes them); a new
one fails the test, and so does an entry of ``KNOWN`` that is gone (drop it then)."""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "macdec_dsl"

BASE = {"errors", "span", "cache", "resources"}
FRONT = {"ast", "parse", "transform", "symbols", "format", "instances", "load"}
IR = {"ir", "validate", "bounds", "model"}
COMPILER = {"lower", "check"}
RUNTIME = {
    "engine", "optimize", "runtime", "simulate", "run_controllers", "exact", "flat", "kernel",
    "observations", "overflow", "policy", "memory", "backend", "stop",
}  # fmt: skip
PLANNERS = {"planners", "solve"}
OUTPUTS = {"generate", "rules", "render", "timeline"}
ENTRY = {"cli", "__main__", "pipeline", "dpomdp", "cases"}
STAGES = {
    "base": BASE,
    "front end": FRONT,
    "ir": IR,
    "compiler": COMPILER,
    "runtime": RUNTIME,
    "planners": PLANNERS,
    "outputs": OUTPUTS,
    "entry": ENTRY,
}
MAY_IMPORT = {
    "base": {"base"},
    "front end": {"base", "front end"},
    "ir": {"base", "ir"},
    "compiler": {"base", "front end", "ir", "compiler"},
    "runtime": {"base", "ir", "runtime"},
    "planners": {"base", "ir", "runtime", "planners"},
    "outputs": {"base", "ir", "runtime", "outputs"},
    "entry": set(STAGES),
}

KNOWN = {
    ("check", "engine"),  # the reachable-error search runs the engine ...
    ("check", "observations"),  # ... decodes observations ...
    ("check", "planners"),  # ... uses the planners' option checks ...
    ("check", "simulate"),  # ... and simulation
    ("overflow", "load"),  # locates an overflowing reward in the domain's source
    ("backend", "planners"),  # a new Ray worker imports the staged planner ahead of its jobs
}


def stage_of(top: str) -> str:
    for name, members in STAGES.items():
        if top in members:
            return name
    raise AssertionError(f"macdec_dsl.{top} belongs to no stage: add it to one in {__file__}")


def imports() -> Iterator[tuple[str, str]]:
    """(importing top-level module or package, imported one) for every macdec_dsl import."""
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        here = parts[0]
        package = list(parts[:-1])  # the folder under macdec_dsl/ (a package's __init__ included)
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            targets: list[list[str]] = []
            if isinstance(node, ast.ImportFrom) and node.level:
                base = package[: len(package) - node.level + 1]
                if node.module:
                    targets.append(base + node.module.split("."))
                else:
                    targets += [[*base, alias.name] for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("macdec_dsl"):
                targets.append((node.module or "").split(".")[1:])
            elif isinstance(node, ast.Import):
                targets += [a.name.split(".")[1:] for a in node.names if a.name.startswith("macdec_dsl.")]
            for target in targets:
                if target and target[0] != here and target[0] != "__version__":
                    yield here, target[0]


def test_every_module_has_a_stage() -> None:
    tops = {p.stem for p in PACKAGE.glob("*.py")} | {
        p.name for p in PACKAGE.iterdir() if (p / "__init__.py").exists()
    }
    for top in sorted(tops - {"__init__"}):
        stage_of(top)


def allowed(here: str, there: str) -> bool:
    if there == "cli":
        return here == "__main__"
    return stage_of(there) in MAY_IMPORT[stage_of(here)]


def test_imports_go_down_the_stages() -> None:
    edges = set(imports())
    bad = sorted(e for e in edges if not allowed(*e) and e not in KNOWN)
    assert not bad, "imports against the stages (docs/architecture.md): " + ", ".join(
        f"{a} -> {b}" for a, b in bad
    )


@pytest.mark.parametrize("edge", sorted(KNOWN))
def test_known_couplings_still_exist(edge: tuple[str, str]) -> None:
    assert not allowed(*edge), f"{edge} is allowed by the rules: drop it from KNOWN"
    assert edge in set(imports()), f"{edge[0]} no longer imports {edge[1]}: drop it from KNOWN"
