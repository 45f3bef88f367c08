"""The packages of invrender import only downward: the graph of "package A imports from package B" over the
source tree (every import statement, inside functions and TYPE_CHECKING blocks too) has no cycle."""

import ast
from pathlib import Path

import invrender

ROOT = Path(invrender.__file__).parent


def _unit(path: Path) -> str:
    """The top-level unit of a source file: its package below invrender (render, accel, ...) or its module."""
    rel = path.relative_to(ROOT)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imported_units(path: Path) -> set[str]:
    """The units of invrender that one source file imports from."""
    rel = path.relative_to(ROOT).with_suffix("")
    package = ["invrender", *rel.parts[:-1]]  # the package a relative import starts from
    units = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else []
            target = base + (node.module.split(".") if node.module else [])
            names = [target + [alias.name] for alias in node.names] if len(target) == 1 else [target]
        elif isinstance(node, ast.Import):
            names = [alias.name.split(".") for alias in node.names]
        else:
            continue
        units.update(t[1] for t in names if len(t) > 1 and t[0] == "invrender")
    return units


def package_graph() -> dict[str, set[str]]:
    """unit -> the other units it imports from (the package's own __init__.py is left out: it re-exports)."""
    graph: dict[str, set[str]] = {}
    for path in sorted(ROOT.rglob("*.py")):
        if path.parent == ROOT and path.name == "__init__.py":
            continue
        unit = _unit(path)
        graph.setdefault(unit, set()).update(_imported_units(path) - {unit})
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the graph as [a, b, ..., a], or None (depth-first search)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(u: str) -> list[str] | None:
        state[u] = 1
        path.append(u)
        for v in sorted(graph.get(u, ())):
            if state.get(v) == 1:
                return path[path.index(v):] + [v]
            if v not in state and (cycle := visit(v)):
                return cycle
        path.pop()
        state[u] = 2
        return None

    for u in sorted(graph):
        if u not in state and (cycle := visit(u)):
            return cycle
    return None


def test_packages_import_only_downward():
    graph = package_graph()
    assert "jacobian" not in graph["optim"], "optim/ imports from jacobian/ (the solver's interface lives in optim/)"
    assert "render" not in graph["accel"], "accel/ imports from render/ (the compiled-loop helpers live in jit.py)"
    assert find_cycle(graph) is None, f"packages import each other in a cycle: {' -> '.join(find_cycle(graph))}"


def test_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_public_names_kept():
    import invrender.jacobian as jacobian
    import invrender.optim as optim

    assert jacobian.JacobianSource is optim.JacobianSource
    assert jacobian.JacobianEstimate is optim.JacobianEstimate
