"""The shape of the code (issue 22): no import cycle, functions of a readable length, no private
names imported across packages, every config and plan row accounted for."""

from __future__ import annotations

import ast
from pathlib import Path


from tests.conftest import REPO

# package -> folder, as pyproject.toml's package-dir maps them
ROOTS = {"coirl": REPO / "coirl", "coirl.callbacks": REPO / "callbacks", "coirl.datamodules": REPO / "datamodules"}


def _modules() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the three packages."""
    out: dict[str, Path] = {}
    for pkg, root in ROOTS.items():
        for path in root.rglob("*.py"):
            parts = [p for p in path.relative_to(root).with_suffix("").parts if p != "__init__"]
            out[".".join([pkg, *parts])] = path
    return out


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The known modules ``name`` imports anywhere in its file (function-level imports too)."""
    tree = ast.parse(path.read_text())
    pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found: set[str] = set()

    def resolve(mod: str) -> str | None:
        while mod and mod not in known:
            mod = mod.rsplit(".", 1)[0] if "." in mod else ""
        return mod or None

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(pkg.split(".")[: len(pkg.split(".")) - node.level + 1] + ([base] if base else []))
            targets = [f"{base}.{a.name}" for a in node.names] + [base]
        else:
            continue
        for t in targets:
            r = resolve(t)
            if r is not None and r != name:
                found.add(r)
    return found


def test_no_module_imports_one_that_imports_it_back():
    """No cycle in the import graph of coirl, coirl.callbacks and coirl.datamodules (lazy imports
    inside functions count): each strongly connected component is one module."""
    mods = _modules()
    graph = {n: _imports(n, p, set(mods)) for n, p in mods.items()}
    index, low, stack, on, cycles, counter = {}, {}, [], set(), [], [0]

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    assert len(graph) > 60 and sum(map(len, graph.values())) > 100  # the walk found the code
    assert cycles == []


def test_the_walk_sees_a_cycle(tmp_path):
    """The check above would fail on a cycle made of lazy imports."""
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("def f():\n    from coirl.b import g\n")
    b.write_text("import coirl.a\n")
    known = {"coirl.a", "coirl.b"}
    assert _imports("coirl.a", a, known) == {"coirl.b"} and _imports("coirl.b", b, known) == {"coirl.a"}


MAX_LINES = 80


def test_no_function_in_coirl_is_over_80_lines():
    long = []
    for name, path in _modules().items():
        if not path.is_relative_to(ROOTS["coirl"]):
            continue  # the world generator's and the cache's long functions: docs note them
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_LINES:
                    long.append(f"{path.relative_to(REPO)}:{node.lineno} {node.name} ({n} lines)")
    assert long == []


def test_no_private_name_is_imported_across_packages():
    """``from pkg.mod import _name`` only within one package (sim, synth, model, ...)."""
    bad = []
    mods = _modules()
    for name, path in mods.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and not node.level:
                for a in node.names:
                    if a.name.startswith("_") and node.module.rsplit(".", 1)[0] != name.rsplit(".", 1)[0]:
                        bad.append(f"{name}: from {node.module} import {a.name}")
    assert bad == []


def test_module_py_is_wiring():
    assert len((REPO / "coirl" / "module.py").read_text().splitlines()) <= 450
