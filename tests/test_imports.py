"""Layers: no import cycles among the packages' own modules, and argv parsing only in the CLI layers.

The imports are read with ast from the source (absolute and relative, at module level and inside
functions, which run later but still tie the modules together). ``from pkg import name`` counts as
importing ``pkg.name`` when that is a module, else ``pkg`` itself; the implicit import of a module's
parent packages does not count (a package's ``__init__`` importing its own submodules is no cycle).
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ROOT / "packages"

# Cycles tolerated for now (none): any other cycle fails the test, and so does a listed one that is gone.
KNOWN_CYCLES: list[set[str]] = []
PARSERS = ("argparse", "tyro")  # what only a package's cli/ layer may import


def modules() -> dict[str, Path]:
    found = {}
    for src in sorted(PACKAGES.glob("*/src")):
        for path in sorted(src.rglob("*.py")):
            parts = path.relative_to(src).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def imports(name: str, path: Path, known: dict[str, Path]) -> tuple[set[str], set[str]]:
    """(own modules that ``name`` imports, top-level names of everything it imports)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    own, anything = set(), set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                anything.add(alias.name.split(".")[0])
                target = alias.name
                while target and target not in known:  # import a.b.c binds a, loads a.b.c
                    target = target.rpartition(".")[0]
                own.add(target)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")
                parent = parent[: len(parent) - node.level + 1]
                base = ".".join(parent + ([base] if base else []))
            anything.add(base.split(".")[0])
            for alias in node.names:
                own.add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base)
    own &= set(known)
    own.discard(name)
    return own, anything


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def loop(graph: dict[str, set[str]], component: list[str]) -> str:
    """One concrete loop through ``component``, written a -> b -> ... -> a."""
    members, start = set(component), component[0]
    paths, seen = [[start]], {start}
    while paths:
        path = paths.pop(0)
        for w in sorted(graph[path[-1]] & members):
            if w == start:
                return " -> ".join([*path, start])
            if w not in seen:
                seen.add(w)
                paths.append([*path, w])
    return " <-> ".join(component)


def graph() -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    known = modules()
    own, anything = {}, {}
    for name, path in known.items():
        own[name], anything[name] = imports(name, path, known)
    return own, anything


def test_the_walk_finds_the_packages_and_their_imports():
    own, anything = graph()
    assert {"hecrl_envs", "hecrl_data.collect", "hecrl_agents.train", "hecrl_agents.cli.train"} <= set(own)
    assert "hecrl_agents.train" in own["hecrl_agents.cli.train"]  # absolute, at module level
    assert "hecrl_agents.generalisation" in own["hecrl_agents.cli.eval"]  # inside a function
    assert "hecrl_agents.encoders.base" in own["hecrl_agents.encoders"]  # from a package __init__
    assert "tyro" in anything["hecrl_data.cli.command"]
    # a loop planted in a copy of the graph is found and named
    planted = {k: set(v) for k, v in own.items()}
    planted["hecrl_agents.train"].add("hecrl_agents.cli.train")
    assert ["hecrl_agents.cli.train", "hecrl_agents.train"] in cycles(planted)
    assert loop(planted, ["hecrl_agents.cli.train", "hecrl_agents.train"]) == (
        "hecrl_agents.cli.train -> hecrl_agents.train -> hecrl_agents.cli.train"
    )


def test_no_import_cycles():
    own, _ = graph()
    found = cycles(own)
    new = [loop(own, c) for c in found if set(c) not in KNOWN_CYCLES]
    assert not new, "import cycles (library below, CLI on top; break each loop):\n  " + "\n  ".join(new)
    gone = [sorted(c) for c in KNOWN_CYCLES if sorted(c) not in found]
    assert not gone, f"these cycles are gone: remove them from KNOWN_CYCLES in {__file__}: {gone}"


def test_only_the_cli_layers_parse_argv_and_nothing_imports_them():
    own, anything = graph()
    in_cli = {name for name in own if name.split(".")[1:2] == ["cli"]}
    parsing = sorted(name for name in own if name not in in_cli and set(PARSERS) & anything[name])
    assert not parsing, f"library modules that import {PARSERS} (move argv parsing to cli/): {parsing}"
    upward = sorted(
        f"{name} imports {target}" for name in own if name not in in_cli for target in own[name] & in_cli
    )
    assert not upward, f"library modules that import the CLI layer: {upward}"
