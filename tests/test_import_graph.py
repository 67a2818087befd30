"""The project's packages import each other without cycles, deferred (function-level) imports included.

A cycle means two modules cannot be understood, tested or changed apart; a deferred import only hides one
from the interpreter, so this test reads every import statement in the source with ``ast`` rather than
importing anything.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("model", "service", "sim", "bench")


def module_name(path: Path) -> str:
    """``service/api/deps.py`` -> ``service.api.deps``; a package's ``__init__.py`` is the package itself."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def source_modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def imported_modules(module: str, path: Path, known: set[str]) -> set[str]:
    """The modules of ``known`` that an import statement anywhere in the file (function bodies included)
    asks for, relative imports resolved. ``import a.b`` depends on ``a.b``; ``from a import b`` on ``a.b``
    when that is a module, else on ``a`` (``b`` is a name defined in ``a/__init__.py`` or ``a.py``)."""
    is_package = path.name == "__init__.py"
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = module.split(".")
                base_parts = parts if is_package else parts[:-1]
                drop = node.level - 1
                if drop > len(base_parts):
                    raise AssertionError(f"{path}: relative import beyond the top-level package")
                base = ".".join(base_parts[: len(base_parts) - drop])
                target = f"{base}.{node.module}" if node.module and base else (node.module or base)
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                names.add(sub if sub in known else target)
    return (names & known) - {module}


def import_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports (itself excluded)."""
    modules = source_modules()
    return {name: imported_modules(name, path, set(modules)) for name, path in modules.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle as ``[a, b, ..., a]``, or None; depth-first search with colours, deterministic order."""
    white, grey, black = 0, 1, 2
    colour = dict.fromkeys(graph, white)
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        colour[node] = grey
        stack.append(node)
        for dep in sorted(graph[node]):
            if colour[dep] == grey:
                return [*stack[stack.index(dep):], dep]
            if colour[dep] == white and (cycle := visit(dep)):
                return cycle
        stack.pop()
        colour[node] = black
        return None

    for start in sorted(graph):
        if colour[start] == white and (cycle := visit(start)):
            return cycle
    return None


def tangles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every group of modules that import each other (a strongly connected component of two or more),
    sorted, so that a failure names all of them at once, not only the first cycle found."""
    reach = {node: _reachable(graph, node) for node in graph}
    seen: set[str] = set()
    found = []
    for node in sorted(graph):
        group = {other for other in reach[node] if node in reach[other]}
        if node in seen or len(group) < 2:
            continue
        seen |= group
        found.append(sorted(group))
    return found


def _reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    todo, seen = [start], {start}
    while todo:
        for dep in graph[todo.pop()]:
            if dep not in seen:
                seen.add(dep)
                todo.append(dep)
    return seen


def test_resolves_relative_and_deferred_imports(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from . import a\nfrom .a import thing\n")
    (pkg / "a.py").write_text("import pkg.sub.c\nthing = 1\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "c.py").write_text("")
    (pkg / "sub" / "b.py").write_text("def f():\n    from ..a import thing\n    from . import c\n"
                                      "    from .. import VERSION\n")
    known = {"pkg", "pkg.a", "pkg.sub", "pkg.sub.b", "pkg.sub.c"}
    assert imported_modules("pkg.sub.b", pkg / "sub" / "b.py", known) == {"pkg", "pkg.a", "pkg.sub.c"}
    assert imported_modules("pkg", pkg / "__init__.py", known) == {"pkg.a"}
    assert imported_modules("pkg.a", pkg / "a.py", known) == {"pkg.sub.c"}


def test_find_cycle_reports_the_loop() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"b"}}) == ["b", "c", "b"]
    graph = {"a": {"b"}, "b": {"a", "c"}, "c": set(), "x": {"y"}, "y": {"z"}, "z": {"x"}}
    assert tangles(graph) == [["a", "b"], ["x", "y", "z"]]
    assert tangles({"a": {"b"}, "b": set()}) == []


def test_graph_sees_the_packages() -> None:
    graph = import_graph()
    assert "service.api.deps" in graph and "model.cctnet" in graph and "sim.generate" in graph
    assert "model.layers" in graph["model.cctnet"]


def test_no_import_cycles() -> None:
    graph = import_graph()
    report = []
    for group in tangles(graph):
        cycle = find_cycle({m: graph[m] & set(group) for m in group}) or []
        report.append(f"{len(group)} modules ({', '.join(group)}), e.g. {' -> '.join(cycle)}")
    assert not report, "import cycles:\n" + "\n".join(report)
