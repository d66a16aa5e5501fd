"""The shape of the code base: small modules, no import cycles, and the layering
analytics <- storage <- sensors <- pipelines (a layer imports nothing from the layers after it).

Only module-level imports count (an import inside a function is deferred on purpose, e.g. the
CLI's heavy libraries); ``if TYPE_CHECKING:`` blocks are left out too."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("analytics", "sensors", "storage", "pipelines", "tests")
MAX_LINES = 400
FORBIDDEN = {"analytics": ("sensors", "storage", "pipelines"), "storage": ("sensors", "pipelines"),
             "sensors": ("pipelines",)}


def _modules() -> dict[str, Path]:
    """Dotted module name -> file, for every Python file of the project's packages."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if "migrations" in path.relative_to(ROOT).parts:  # Alembic scripts, not imported by the code
                continue
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or \
        (isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def _top_level_imports(tree: ast.Module):
    """Import nodes executed when the module is imported (also inside top-level try/if blocks)."""
    stack = list(tree.body)
    while stack:
        node = stack.pop(0)
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, ast.If) and not _is_type_checking(node):
            stack.extend(node.body + node.orelse)
        elif isinstance(node, ast.Try):
            stack.extend(node.body + node.orelse + node.finalbody + [n for h in node.handlers for n in h.body])


def _resolve(name: str) -> str | None:
    """The project module ``name`` refers to (itself, or the nearest package above it), else None."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def _imports(module: str, path: Path) -> set[str]:
    """Project modules that ``module`` imports at module level, relative imports resolved."""
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in _top_level_imports(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        else:
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[:len(anchor) - (node.level - 1)] if node.level > 1 else anchor
                base = ".".join(anchor + ([base] if base else []))
            # "from pkg import name": name may be a submodule, and pkg itself is imported
            targets = [f"{base}.{a.name}" for a in node.names] + [base]
        for t in targets:
            r = _resolve(t)
            if r is not None and r != module:
                found.add(r)
    return found


GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as [a, b, ..., a], or None (iterative depth-first search)."""
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    for start in sorted(graph):
        if state.get(start):
            continue
        path, iters = [start], [iter(sorted(graph[start]))]
        state[start] = 1
        while path:
            nxt = next(iters[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                iters.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            elif not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                iters.append(iter(sorted(graph.get(nxt, ()))))
    return None


def test_no_module_over_400_lines():
    long = {str(p.relative_to(ROOT)): n for p in MODULES.values()
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines (split them): {long}"


def test_no_import_cycle():
    cycle = _cycle(GRAPH)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_graph_sees_imports():
    """The checker itself: relative and absolute imports are resolved to project modules."""
    assert "pipelines.service" in GRAPH["pipelines.demo"]                # absolute
    assert "pipelines.bench.targets" in GRAPH["pipelines.bench.accuracy"]  # relative (from .targets import ...)
    assert "analytics.profile" in GRAPH["sensors.simulator"]
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_layering():
    bad = sorted(f"{m} imports {t}" for m, targets in GRAPH.items() for t in targets
                 if t.split(".")[0] in FORBIDDEN.get(m.split(".")[0], ()))
    assert not bad, "layering (analytics <- storage <- sensors <- pipelines) broken: " + "; ".join(bad)
