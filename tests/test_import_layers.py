"""The import graph stays one-way (grimp, the engine of import-linter).

* No import cycles between modules.
* Layers, highest first: ``navstack`` (the CLI) > ``services`` > ``deploy`` > ``shared``. Nothing
  imports a module of a higher layer, directly or through a chain.
* Services are independent of each other: a service imports ``shared/``, ``deploy/`` and its own
  package only. The contracts several services read (the grid, the world model, the CDR codec
  and the ROS keys of the Go2 bridge) live in ``shared/``, so the sim's bridge mode needs no
  exception either.
* ``navstack eval``'s report reads the sim and the tuner through their public APIs only.
* An import inside a function is allowed only where it keeps a heavy dependency off a path that
  does not need it; each such place is listed here with the reason.

Imports under ``if TYPE_CHECKING:`` count like any other.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import grimp
import networkx as nx
import pytest

REPO = Path(__file__).resolve().parents[1]
LAYERS = ("navstack", "services", "deploy", "shared")  # highest first
SERVICES = tuple(sorted(p.parent.name for p in (REPO / "services").glob("*/__init__.py")))
REPORT_MAY_IMPORT = {"services.sim.api", "services.tuner.api"}
FUNCTION_IMPORTS = {  # (module, function): why its imports wait until it runs
    ("navstack.cli", "_handler"): "each subcommand's module: optuna, matplotlib, casadi, pybullet, Foxglove",
    ("navstack.mission", "run"): "the Foxglove SDK with --record/--foxglove, matplotlib with --png",
    ("navstack.up", "up"): "the Foxglove SDK with --foxglove",
    ("services.sim.tools", "world_show"): "matplotlib, for world show only",
    ("services.sim.tools", "_draw_dynamic"): "matplotlib, for world show only",
    ("shared.footprint", "paired_clearance_matrix"): "numba, where distances are measured, not at every start",
}


@pytest.fixture(scope="module")
def graph() -> grimp.ImportGraph:
    return grimp.build_graph(*LAYERS)


def _describe(dependencies: set[grimp.PackageDependency]) -> list[str]:
    return sorted(
        f"{d.importer} -> {d.imported}: " + "; ".join(sorted(_route(r) for r in d.routes)) for d in dependencies
    )


def _route(route: grimp.Route) -> str:
    """One chain of a route: 'a -> b -> c' (a route with several heads or tails lists them)."""
    heads = "|".join(sorted(route.heads))
    tails = "|".join(sorted(route.tails))
    return " -> ".join([heads, *route.middle, tails])


def test_there_are_no_import_cycles(graph: grimp.ImportGraph) -> None:
    edges = nx.DiGraph(
        (importer, imported)
        for importer in graph.modules
        for imported in graph.find_modules_directly_imported_by(importer)
    )
    cycles = []
    for component in nx.strongly_connected_components(edges):
        if len(component) > 1:
            cycle = nx.find_cycle(edges.subgraph(component))
            cycles.append(" -> ".join([a for a, _ in cycle] + [cycle[0][0]]))
    assert not cycles, "import cycles:\n" + "\n".join(sorted(cycles))


def test_no_layer_imports_a_higher_one(graph: grimp.ImportGraph) -> None:
    illegal = graph.find_illegal_dependencies_for_layers(layers=LAYERS)
    assert not illegal, "imports against the layers navstack > services > deploy > shared:\n" + "\n".join(
        _describe(illegal)
    )


def test_services_import_no_other_service(graph: grimp.ImportGraph) -> None:
    assert {"sim", "mapper", "planner", "mpc", "tuner", "ros2_adapter"} <= set(SERVICES)
    illegal = graph.find_illegal_dependencies_for_layers(
        layers=[grimp.Layer(*SERVICES, independent=True)], containers={"services"}
    )
    assert not illegal, "a service imports another (contracts belong in shared/):\n" + "\n".join(_describe(illegal))


def test_the_eval_report_reads_the_sim_and_tuner_through_their_apis(graph: grimp.ImportGraph) -> None:
    imported = {m for m in graph.find_modules_directly_imported_by("navstack.eval_report") if m.startswith("services")}
    assert imported, "the report draws from the sim and the tuner"
    assert imported <= REPORT_MAY_IMPORT, f"navstack.eval_report imports {sorted(imported - REPORT_MAY_IMPORT)}"


def _function_imports(path: Path) -> Iterator[tuple[str, int]]:
    """(function, line) of every import statement inside a function of ``path``."""
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            for inner in ast.walk(node):
                if isinstance(inner, ast.Import | ast.ImportFrom):
                    yield node.name, inner.lineno


def test_imports_inside_functions_are_the_listed_ones() -> None:
    found: dict[tuple[str, str], list[int]] = {}
    for layer in LAYERS:
        for path in sorted((REPO / layer).rglob("*.py")):
            module = ".".join(path.relative_to(REPO).with_suffix("").parts).removesuffix(".__init__")
            for function, line in _function_imports(path):
                found.setdefault((module, function), []).append(line)
    unlisted = [
        f"{m}.{f} (line {', '.join(map(str, lines))})"
        for (m, f), lines in found.items()
        if (m, f) not in FUNCTION_IMPORTS
    ]
    assert not unlisted, (
        "imports inside functions: move them to the top of the module, or (only to keep a heavy "
        "dependency off a path that does not need it) list the function in FUNCTION_IMPORTS:\n" + "\n".join(unlisted)
    )
    assert set(found) >= set(FUNCTION_IMPORTS), f"listed but gone: {sorted(set(FUNCTION_IMPORTS) - set(found))}"
