"""The package map holds (docs/contributing.md): no import cycle among the modules of endomix/ and
matcher/, counting imports inside functions, and the lower layers never import the layers above them.

The graph comes from the source (``ast``), so nothing is imported: every ``import`` and ``from ...
import`` anywhere in a module (top level, functions, ``TYPE_CHECKING`` blocks) is an edge, as is
``importlib.import_module("literal")``; a lower layer may not even hold a module name of an upper
one as a string (a lookup by name is a hidden upward import). ``from pkg import name`` is an edge to
``pkg.name`` when that is a module, else to ``pkg``. A package's ``__init__`` is the node of the package.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("endomix", "matcher")
#: Layers that must not import the CLI layer or the model code above them.
LOWER = ("endomix.features", "endomix.labels", "endomix.ingest", "endomix.shards")
UPPER = ("endomix.cli", "matcher")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(p.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = p
    return mods


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def import_graph() -> dict[str, set[str]]:
    """Module -> the modules of endomix/ and matcher/ it imports (anywhere in its source)."""
    mods = _modules()

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for mod, path in mods.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join(up + ([node.module] if node.module else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None))
                  == "import_module" and node.args and isinstance(node.args[0], ast.Constant)
                  and isinstance(node.args[0].value, str)):
                targets = [node.args[0].value]
            for t in targets:
                if t.split(".")[0] in PACKAGES and (r := resolve(t)) is not None and r != mod:
                    deps.add(r)
        graph[mod] = deps
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle (its modules, the first repeated at the end), or None."""
    state: dict[str, int] = {}  # 1 on the current path, 2 done
    path: list[str] = []

    def visit(v: str) -> list[str] | None:
        state[v] = 1
        path.append(v)
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                return path[path.index(w):] + [w]
            if w not in state and (c := visit(w)) is not None:
                return c
        state[v] = 2
        path.pop()
        return None

    for v in sorted(graph):
        if v not in state and (c := visit(v)) is not None:
            return c
    return None


def test_the_graph_sees_function_level_imports():
    graph = import_graph()
    assert "endomix.labels.sfm.seed_cache" in graph
    # seed_cache.py imports the feature cache inside functions only
    assert "endomix.features.cache" in graph["endomix.labels.sfm.seed_cache"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycles():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_lower_layers_do_not_import_the_cli_or_matcher():
    bad = sorted(f"{m} -> {d}" for m, deps in import_graph().items()
                 if any(_within(m, low) for low in LOWER) for d in deps if any(_within(d, up) for up in UPPER))
    assert not bad, "imports from a layer above: " + "; ".join(bad)


def test_lower_layers_do_not_name_upper_modules_in_strings():
    """No hidden upward dependency: a string that is exactly an upper module's name (for importlib)."""
    name = re.compile(r"matcher(\.\w+)+|endomix\.cli(\.\w+)*")
    bad = []
    for mod, path in _modules().items():
        if any(_within(mod, low) for low in LOWER):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Constant) and isinstance(node.value, str) and name.fullmatch(node.value):
                    bad.append(f"{mod}:{node.lineno} {node.value!r}")
    assert not bad, "upper modules named by string: " + "; ".join(bad)
