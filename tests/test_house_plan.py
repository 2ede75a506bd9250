"""The house plan's import and size rules (issue #24), checked on the source text: nothing here imports the package,
so it runs in well under a second and never loads torch.

- No import circle between modules of harvestcli/: every `import` counts, function-local ones too, since a lazy
  import that comes back round still ties the two modules together (and runs at the first call).
- No import circle between the stage packages of harvestcli/core (detect, segment, octree, io, nn, train,
  pipeline, ...; each module directly under core/ counts as its own node).
- harvestcli.core never imports harvestcli.commands, harvestcli.cli, typer or rich: core returns results and
  raises; the commands parse and render.
- No file in harvestcli/ over 500 lines unless its module docstring has a line that starts with
  "Longer than 500 lines because" and says why.
- No relative imports, in the package nor in tests/, benchmarks/, scripts/.

An import resolves to the most specific module of harvestcli that exists: `from harvestcli.core.io import sources`
is an edge to harvestcli.core.io.sources, `from harvestcli.core.io import open_source` one to the package's
__init__ (also from a module inside that package: the __init__ may still be half run then). The parent packages
that Python runs before a module, unasked, are not edges.
"""

from __future__ import annotations

import ast
import collections
import functools
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "harvestcli"
MAX_LINES = 500
LONG_FILE_MARKER = "Longer than 500 lines because"
CORE_MUST_NOT_IMPORT = ("harvestcli.commands", "harvestcli.cli", "typer", "rich")
RELATIVE_HINT = re.compile(r"^\s*from\s+\.", re.MULTILINE)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES: dict[str, Path] = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}
TREES: dict[str, ast.Module] = {m: ast.parse(p.read_text(encoding="utf-8"), str(p)) for m, p in MODULES.items()}


@functools.cache
def _imported_names(mod: str) -> list[tuple[int, str]]:
    """(line, dotted name) of every import anywhere in the module; relative ones resolved against `mod`."""
    is_pkg = MODULES[mod].name == "__init__.py"
    out = []
    for node in ast.walk(TREES[mod]):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # the relative-import test fails on these; resolve them anyway for the graph
                base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            for a in node.names:  # `from pkg import sub` imports the module pkg.sub where there is one
                cand = f"{name}.{a.name}"
                out.append((node.lineno, cand if cand in MODULES else name))
    return out


def _own_module(name: str) -> str | None:
    """The most specific module of harvestcli that `name` names (or lies in); None outside the package."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


@functools.cache
def _module_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = collections.defaultdict(set)
    for mod in TREES:
        for _, name in _imported_names(mod):
            target = _own_module(name)
            if target and target != mod:
                graph[mod].add(target)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[tuple[list[str], list[str]]]:
    """For each set of more than one node that all reach each other (Tarjan's strongly connected components): one
    concrete circle a -> b -> ... -> a in it, and the whole set."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    sccs: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                sccs.append(sorted(comp))

    nodes = sorted(set(graph) | {w for ws in graph.values() for w in ws})
    for v in nodes:
        if v not in index:
            visit(v)
    return [(_one_circle(graph, comp), comp) for comp in sccs]


def _one_circle(graph: dict[str, set[str]], comp: list[str]) -> list[str]:
    """The shortest way from comp's first node back to itself, inside comp (breadth first)."""
    members, start = set(comp), comp[0]
    prev: dict[str, str] = {}
    queue = collections.deque([start])
    while queue:
        v = queue.popleft()
        for w in sorted(graph.get(v, ())):
            if w not in members:
                continue
            if w == start:
                path = [v]
                while path[-1] != start:
                    path.append(prev[path[-1]])
                return [*reversed(path), start]
            if w not in prev:
                prev[w] = v
                queue.append(w)
    return [*comp, comp[0]]  # not reached: comp is strongly connected


def _stage(mod: str) -> str | None:
    """The stage package of core a module belongs to (harvestcli.core.io.recording.tf -> harvestcli.core.io); a
    module directly under core is its own node; None outside core."""
    parts = mod.split(".")
    if parts[:2] != ["harvestcli", "core"] or len(parts) < 3:
        return None
    return ".".join(parts[:3])


def _fmt(circles: list[tuple[list[str], list[str]]]) -> str:
    lines = []
    for circle, comp in circles:
        lines.append(" -> ".join(circle))
        if len(comp) > len(circle) - 1:
            lines.append(f"    (all {len(comp)} tied together: {', '.join(comp)})")
    return "\n".join(lines)


def test_the_graph_sees_the_package():
    # a guard for the tests below: an empty graph has no circles either
    graph = _module_graph()
    assert "harvestcli.core" in MODULES and "harvestcli.cli" in MODULES
    assert any("harvestcli.core.errors" in targets for targets in graph.values())
    assert _stage("harvestcli.core.io.recording.tf") == "harvestcli.core.io"


def test_no_import_circle_between_modules():
    circles = _cycles(_module_graph())
    head = f"{len(circles)} import circle(s) in harvestcli/ (function-local imports count):"
    assert not circles, head + "\n" + _fmt(circles)


def test_no_import_circle_between_core_stage_packages():
    stages: dict[str, set[str]] = collections.defaultdict(set)
    for mod, targets in _module_graph().items():
        a = _stage(mod)
        for t in targets:
            b = _stage(t)
            if a and b and a != b:
                stages[a].add(b)
    circles = _cycles(stages)
    assert not circles, f"{len(circles)} circle(s) between core's stage packages:\n" + _fmt(circles)


def test_core_never_imports_commands_cli_typer_or_rich():
    found = []
    for mod in TREES:
        if not (mod == "harvestcli.core" or mod.startswith("harvestcli.core.")):
            continue
        for line, name in _imported_names(mod):
            if any(name == bad or name.startswith(bad + ".") for bad in CORE_MUST_NOT_IMPORT):
                found.append(f"{MODULES[mod].relative_to(REPO)}:{line}: imports {name}")
    assert not found, "core must not import the CLI layer:\n" + "\n".join(found)


def test_no_file_over_500_lines_without_a_reason():
    too_long = []
    for mod, path in MODULES.items():
        n = len(path.read_text(encoding="utf-8").splitlines())
        if n <= MAX_LINES:
            continue
        doc = ast.get_docstring(TREES[mod]) or ""
        if not any(line.strip().startswith(LONG_FILE_MARKER) for line in doc.splitlines()):
            too_long.append(f"{path.relative_to(REPO)}: {n} lines")
    assert not too_long, (f"files over {MAX_LINES} lines whose docstring has no line starting "
                          f"'{LONG_FILE_MARKER} ...':\n" + "\n".join(too_long))


@pytest.mark.parametrize("folder", ["harvestcli", "tests", "benchmarks", "scripts"])
def test_no_relative_imports(folder):
    found = []
    for path in sorted((REPO / folder).rglob("*.py")):
        text = path.read_text(encoding="utf-8")
        if not RELATIVE_HINT.search(text):  # parse only the files that may have one: a third of a second saved
            continue
        tree = TREES.get(_module_name(path)) if folder == "harvestcli" else None
        for node in ast.walk(tree or ast.parse(text, str(path))):
            if isinstance(node, ast.ImportFrom) and node.level:
                found.append(f"{path.relative_to(REPO)}:{node.lineno}: from {'.' * node.level}{node.module or ''}")
    assert not found, "relative imports (the house plan has absolute ones only):\n" + "\n".join(found)
