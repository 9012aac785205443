"""The package's layout: no import cycle between its modules, through imports at module level
or inside functions (``if TYPE_CHECKING:`` blocks, which never run, are not imports)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "bptdata"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(tree: ast.AST):
    """Every import statement in ``tree``, at any depth, less those under ``if TYPE_CHECKING``."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            yield from (n for child in node.orelse for n in _imports_of(child))
            continue
        yield from _imports_of(node)


def _imports_of(node: ast.AST):
    if isinstance(node, (ast.Import, ast.ImportFrom)):
        yield node
    yield from _imports(node)


def import_graph(sources: dict[str, str] | None = None) -> dict[str, set[str]]:
    """Module -> the bptdata modules it imports, at module level or in a function.

    ``sources``: module name -> source text (a package ``__init__`` named as the package, its
    path ending ``/__init__``); the package's own files when None.
    """
    if sources is None:
        sources = {}
        for f in PACKAGE.rglob("*.py"):
            key = _module_name(f) + ("/__init__" if f.name == "__init__.py" else "")
            sources[key] = f.read_text()
    files = {k.removesuffix("/__init__") for k in sources}
    graph = {}
    for key, text in sources.items():
        name = key.removesuffix("/__init__")
        package = name.split(".") if key.endswith("/__init__") else name.split(".")[:-1]
        deps = set()
        for node in _imports(ast.parse(text)):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package[: len(package) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    deps.add(sub if sub in files else target)
            else:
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


def test_the_graph_counts_imports_inside_functions():
    """A circle closed by an import inside a function is found; a TYPE_CHECKING one is not."""
    sources = {
        "p/__init__": "",
        "p.a": "from . import b\n",
        "p.b": "def late():\n    from .a import thing\n",
        "p.c": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .d import T\n",
        "p.d": "from .c import x\n",
    }
    graph = import_graph(sources)
    assert graph["p.b"] == {"p.a"} and graph["p.c"] == set()
    assert cycles(graph) == [["p.a", "p.b"]]


def test_no_import_cycle_between_modules():
    graph = import_graph()
    assert "bptdata.ingest.stage" in graph and "bptdata.dataset" in graph["bptdata.tokenize.stage"]
    assert "bptdata.run.ray" in graph["bptdata.run.engine"]  # a lazy import is counted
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
