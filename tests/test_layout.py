"""The package's layering: no import cycle, and no library module imports the command line.

Every `import` of the package's own modules counts, also those inside functions (a lazy
import is still a dependency). Pure `ast`, no JAX.
"""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent / "atcm_jax"


def _modules() -> dict:
    out = {}
    for f in ROOT.rglob("*.py"):
        parts = f.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = f
    return out


def _graph() -> dict:
    mods = _modules()
    graph = {}
    for name, f in mods.items():
        pkg = name if f.name == "__init__.py" else name.rsplit(".", 1)[0]
        deps = set()
        for node in ast.walk(ast.parse(f.read_text())):
            targets = []
            if isinstance(node, ast.ImportFrom):
                base = pkg
                for _ in range(max(node.level - 1, 0)):
                    base = base.rsplit(".", 1)[0]
                mod = node.module if not node.level else (
                    f"{base}.{node.module}" if node.module else base)
                targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in mods else mod
                           for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            deps |= {t for t in targets if t in mods and t != name}
        # a submodule's import of its own package (its __init__) is not a dependency cycle
        parents = {".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1)}
        graph[name] = deps - parents
    return graph


def _cycles(graph) -> list:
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


def test_the_checker_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle():
    graph = _graph()
    assert "atcm_jax.world" in graph and "atcm_jax.cli.common" in graph
    assert _cycles(graph) == []


def test_library_never_imports_the_command_line():
    graph = _graph()
    users = sorted(m for m, deps in graph.items()
                   if not m.startswith("atcm_jax.cli") and m != "atcm_jax.__main__"
                   and any(d == "atcm_jax.cli" or d.startswith("atcm_jax.cli.") for d in deps))
    assert users == []


def test_no_private_name_is_imported_across_modules():
    """``from .x import _name`` reaches into another module's internals (a layering leak):
    what modules share is public."""
    bad = []
    for f in list(ROOT.rglob("*.py")) + list((ROOT.parent / "benchmarks").glob("*.py")):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module != "__future__":
                bad += [f"{f.name}: {a.name}" for a in node.names
                        if a.name.startswith("_") and not a.name.startswith("__")]
    assert bad == []
