"""The package's layout: no import cycle between its modules (module-level imports)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "bptdata"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Module -> the bptdata modules it imports at module level (not inside functions)."""
    files = {_module_name(f): f for f in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in files.items():
        package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        deps = set()
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package[: len(package) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    deps.add(sub if sub in files else target)
            elif isinstance(node, ast.Import):
                deps.update(alias.name for alias in node.names)
        graph[name] = {d for d in deps if d in files and d != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle_between_modules():
    graph = import_graph()
    assert "bptdata.ingest.stage" in graph and "bptdata.dataset" in graph["bptdata.tokenize"]
    assert cycles(graph) == []


def test_every_import_the_docs_show_works():
    """README and docs/ show Python imports of bptdata; each must import from this layout."""
    import importlib
    import re

    root = PACKAGE.parent
    pattern = re.compile(r"^\s*from (bptdata[\w.]*) import ([\w, ]+)$", re.M)
    found = []
    for page in [root / "README.md", *sorted((root / "docs").glob("*.md"))]:
        for module, names in pattern.findall(page.read_text()):
            for name in (n.strip() for n in names.split(",")):
                found.append((page.name, module, name))
    assert len(found) > 10
    missing = []
    for page, module, name in found:
        try:
            mod = importlib.import_module(module)
            getattr(mod, name)
        except (ImportError, AttributeError) as exc:
            missing.append(f"{page}: from {module} import {name} ({exc})")
    assert missing == []
