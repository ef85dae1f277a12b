"""The import graph of our own code: no cycles, and imports point one way.

Layering (README "Architecture"): models <- workers <- backend; bench and tests may import
anything, nothing but bench and tests imports bench. Every `import` counts, at module level or
inside a function, absolute or relative. The graph is read from the source with `ast`, nothing
is imported.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Mapping
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOTS = ("backend", "workers", "models", "bench")

# Who may import whom: a module under the key may import only modules under these roots.
ALLOWED = {
    "models": {"models"},
    "workers": {"models", "workers"},
    "backend": {"models", "workers", "backend"},
    "bench": {"models", "workers", "backend", "bench"},
}


def discover(repo: Path = REPO, roots: Iterable[str] = ROOTS) -> dict[str, Path]:
    """Our modules by dotted name ('a.b' for a/b.py and for a/b/__init__.py) -> source file."""
    modules: dict[str, Path] = {}
    for root in roots:
        for path in sorted((repo / root).rglob("*.py")):
            parts = path.relative_to(repo).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join(parts)] = path
    return modules


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def _imported_names(tree: ast.AST, name: str, is_package: bool) -> set[str]:
    """Every dotted name `tree` imports, relative ones made absolute; 'pkg.name' for
    `from pkg import name` (the caller decides whether that is a module or an attribute)."""
    package = name if is_package else name.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".")
                base_parts = base_parts[: len(base_parts) - (node.level - 1)]
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names if alias.name != "*")
    return names


def _targets(imported: str, modules: Mapping[str, Path]) -> set[str]:
    """The concrete modules of ours that importing `imported` runs: the longest prefix that is
    a module (so 'pkg.attr' is 'pkg' unless pkg/attr.py exists), plus each package __init__
    above it (importing a.b.c runs a/__init__.py and a/b/__init__.py)."""
    parts = imported.split(".")
    if parts[0] not in {name.split(".")[0] for name in modules}:
        return set()
    while parts and ".".join(parts) not in modules:
        parts.pop()
    return {".".join(parts[:i]) for i in range(1, len(parts) + 1)} & modules.keys()


def build_graph(modules: Mapping[str, Path]) -> dict[str, set[str]]:
    """Module -> the modules of ours it imports.

    A module's own ancestor packages are left out: their __init__ has already run before the
    module's first line, so the edge adds no ordering (and would make every package whose
    __init__ imports a submodule a cycle)."""
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        ancestors = {name.rsplit(".", i)[0] for i in range(1, name.count(".") + 1)}
        edges: set[str] = set()
        for imported in _imported_names(tree, name, _is_package(path)):
            edges |= _targets(imported, modules)
        graph[name] = edges - ancestors - {name}
    return graph


def find_cycles(graph: Mapping[str, Iterable[str]]) -> list[list[str]]:
    """One cycle [a, b, ..., a] for each strongly connected component with more than one module
    (Tarjan's algorithm, iterative), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    components: list[set[str]] = []
    succ = {node: sorted(set(targets)) for node, targets in graph.items()}
    for targets in list(succ.values()):
        for t in targets:
            succ.setdefault(t, [])

    for start in sorted(succ):
        if start in index:
            continue
        work = [(start, 0)]
        while work:
            node, i = work.pop()
            if i == 0:
                index[node] = low[node] = len(index)
                stack.append(node)
                on_stack.add(node)
            if i < len(succ[node]):
                work.append((node, i + 1))
                nxt = succ[node][i]
                if nxt not in index:
                    work.append((nxt, 0))
                elif nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
                continue
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = set()
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.add(member)
                    if member == node:
                        break
                if len(component) > 1:
                    components.append(component)
    return sorted(_cycle_in(component, succ) for component in components)


def _cycle_in(component: set[str], succ: Mapping[str, list[str]]) -> list[str]:
    """A shortest cycle through the component's first module (breadth-first), as a path."""
    start = min(component)
    came_from: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt_frontier = []
        for node in frontier:
            for nxt in succ[node]:
                if nxt == start:
                    path = [node]
                    while path[-1] != start:
                        path.append(came_from[path[-1]])
                    return [start, *reversed(path[:-1]), start]
                if nxt in component and nxt not in came_from:
                    came_from[nxt] = node
                    nxt_frontier.append(nxt)
        frontier = nxt_frontier
    raise AssertionError(f"no cycle through {start}")


def layering_violations(graph: Mapping[str, Iterable[str]]) -> list[str]:
    """'importer -> imported' for each import that points the wrong way."""
    bad = []
    for importer, targets in sorted(graph.items()):
        allowed = ALLOWED[importer.split(".")[0]]
        bad += [f"{importer} -> {t}" for t in sorted(targets) if t.split(".")[0] not in allowed]
    return bad


GRAPH = build_graph(discover())


def test_no_import_cycles():
    cycles = find_cycles(GRAPH)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_layering():
    bad = layering_violations(GRAPH)
    assert not bad, "imports against models <- workers <- backend (bench last):\n" + "\n".join(bad)


def test_graph_sees_our_imports():
    """The parser finds the imports the layering rests on (guards against an empty graph)."""
    assert len(GRAPH) > 50
    assert "models.shapes" in GRAPH["workers.planning.fastsearch"]
    assert "backend.orm" in GRAPH["backend.jobs.runner"]


def test_find_cycles_on_synthetic_graph():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e", "d"}}
    assert find_cycles(graph) == [["a", "b", "c", "a"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []
    assert find_cycles({"x": {"y"}, "y": {"x"}, "p": {"q"}, "q": {"p"}}) == [
        ["p", "q", "p"],
        ["x", "y", "x"],
    ]


def test_graph_rules_on_synthetic_tree(tmp_path):
    """Relative imports, `from pkg import submodule`, `from pkg import name`, imports inside
    functions, and package __init__ edges, on a tiny tree."""
    files = {
        "models/__init__.py": "",
        "models/a.py": "def f():\n    from . import b\n",
        "models/b.py": "from models import a\n",
        "workers/__init__.py": "from models.a import f\n",
        "workers/sub/__init__.py": "",
        "workers/sub/x.py": "from ..sub import y\nfrom models import CONST\n",
        "workers/sub/y.py": "import backend.app\n",
        "backend/__init__.py": "",
        "backend/app.py": "import numpy\nfrom workers.sub.x import g\n",
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    graph = build_graph(discover(tmp_path, ("models", "workers", "backend")))
    assert graph["models.a"] == {"models.b"}
    assert graph["models.b"] == {"models.a"}
    assert graph["workers"] == {"models", "models.a"}
    assert graph["workers.sub.x"] == {"workers.sub.y", "models"}
    assert graph["backend.app"] == {"workers", "workers.sub", "workers.sub.x"}
    assert find_cycles(graph) == [
        ["backend.app", "workers.sub.x", "workers.sub.y", "backend.app"],
        ["models.a", "models.b", "models.a"],
    ]
    assert layering_violations(graph) == [
        "workers.sub.y -> backend",
        "workers.sub.y -> backend.app",
    ]
