"""The import directions of docs/architecture.md, checked on the source (ast, nothing imported).

Every `import` and `from ... import` of ehs_hil/, sim_target/ and hil_testkit/ is read,
also the ones inside functions (a lazy import is still a dependency). The rules:

- the library (`ehs_hil` without `ehs_hil.cli`) never imports `sim_target`: the virtual
  drive uses the library, never the reverse. `ehs_hil.cli` is the composition root (it
  wires the drive into `ehs-hil target`) and may.
- nothing outside `ehs_hil.cli` imports `ehs_hil.cli` (`ehs_hil.__main__`, the entry
  point, is part of the shell).
- the virtual drive does not use the controller's session (`ehs_hil.session`).
- `hil_testkit` (fuzzing, fault lab, bus observer) is imported only by tests and tools:
  no module of ehs_hil/ or sim_target/ imports it.
- no import cycle between units. A unit is a package folder (`ehs_hil.logs`,
  `sim_target`, ...) or a module at the top of `ehs_hil` (`ehs_hil.session`); imports
  inside one unit are free.

KNOWN lists today's violations by name, with who removes them: the test prints them, fails
on any violation that is not in it, and fails on an entry that no longer occurs (so the
list only shrinks: delete the entry with the import).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOPS = ("ehs_hil", "sim_target", "hil_testkit")
SHELL = ("ehs_hil.cli", "ehs_hil.__main__")

# (importing module, imported module): why it is still here, and who removes it.
KNOWN: dict[tuple[str, str], str] = {
    # empty since branch `seam` (e7d7ba9) moved set_realtime_priority and StreamStats to
    # ehs_hil.bridge: sim_target.node imported ehs_hil.cli.run and ehs_hil.session before
}


# The map of docs/architecture.md: what each unit of the library may import (besides
# itself and `ehs_hil`, the root package with __version__). A new unit, or a new
# dependency, is a decision: add it here and to the table of docs/architecture.md.
LAYERS: dict[str, set[str]] = {
    "ehs_hil.physics": set(),
    "ehs_hil.protocol": set(),
    "ehs_hil.control": {"ehs_hil.physics"},
    "ehs_hil.metrics": {"ehs_hil.physics"},
    "ehs_hil.quality": {"ehs_hil.physics", "ehs_hil.metrics"},
    "ehs_hil.scenarios": {"ehs_hil.physics"},
    "ehs_hil.progress": set(),
    "ehs_hil.provenance": set(),
    "ehs_hil.hostcheck": set(),
    "ehs_hil.busload": set(),
    "ehs_hil.transport": {"ehs_hil.protocol"},
    "ehs_hil.links": {"ehs_hil.protocol", "ehs_hil.physics", "ehs_hil.scenarios", "ehs_hil.busload"},
    "ehs_hil.simulation": {"ehs_hil.physics", "ehs_hil.control", "ehs_hil.metrics", "ehs_hil.quality",
                           "ehs_hil.scenarios"},
    "ehs_hil.session": {"ehs_hil.physics", "ehs_hil.control", "ehs_hil.protocol", "ehs_hil.metrics",
                        "ehs_hil.scenarios", "ehs_hil.simulation", "ehs_hil.links"},
    "ehs_hil.faults": {"ehs_hil.protocol", "ehs_hil.session", "ehs_hil.transport"},
    "ehs_hil.logs": {"ehs_hil.physics", "ehs_hil.control", "ehs_hil.protocol", "ehs_hil.metrics",
                     "ehs_hil.scenarios", "ehs_hil.simulation", "ehs_hil.session", "ehs_hil.provenance",
                     "ehs_hil.links"},
    "ehs_hil.report": {"ehs_hil.physics", "ehs_hil.control", "ehs_hil.protocol", "ehs_hil.links", "ehs_hil.metrics",
                       "ehs_hil.quality", "ehs_hil.scenarios", "ehs_hil.simulation", "ehs_hil.session",
                       "ehs_hil.provenance", "ehs_hil.progress", "ehs_hil.logs"},
    "ehs_hil.bridge": {"ehs_hil.physics", "ehs_hil.control", "ehs_hil.protocol", "ehs_hil.links",
                       "ehs_hil.transport", "ehs_hil.hostcheck", "ehs_hil.progress", "ehs_hil.provenance",
                       "ehs_hil.metrics", "ehs_hil.quality", "ehs_hil.scenarios", "ehs_hil.simulation",
                       "ehs_hil.session", "ehs_hil.faults", "ehs_hil.logs", "ehs_hil.report"},
    "ehs_hil.identify": {"ehs_hil.physics", "ehs_hil.control", "ehs_hil.protocol", "ehs_hil.links", "ehs_hil.metrics",
                         "ehs_hil.scenarios", "ehs_hil.simulation", "ehs_hil.session", "ehs_hil.logs"},
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    found = {}
    for top in TOPS:
        folder = ROOT / top
        if folder.is_dir():
            for path in folder.rglob("*.py"):
                if "__pycache__" not in path.parts:
                    found[_module_name(path)] = path
    return found


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """The project modules `name` imports, resolved to the most specific module that exists."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            # `from pkg import mod` imports the module pkg.mod
            targets = [f"{module}.{a.name}" if f"{module}.{a.name}" in MODULES else module for a in node.names]
        else:
            continue
        for target in targets:
            if target.split(".")[0] not in TOPS:
                continue
            while target not in MODULES and "." in target:  # `import ehs_hil.x.Name` -> ehs_hil.x
                target = target.rpartition(".")[0]
            out.add(target)
    return out


EDGES = {(name, target) for name, path in MODULES.items() for target in _imports(name, path) if target != name}


def _within(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def _unit(module: str) -> str:
    parts = module.split(".")
    if parts[0] != "ehs_hil" or len(parts) == 1:
        return parts[0]
    return ".".join(parts[:2])


def _violations(edges: set[tuple[str, str]] = EDGES) -> dict[tuple[str, str], str]:
    found: dict[tuple[str, str], str] = {}
    for src, dst in sorted(edges):
        in_shell = any(_within(src, s) for s in SHELL)
        if _within(src, "ehs_hil") and not in_shell and _within(dst, "sim_target"):
            found[(src, dst)] = "the library imports sim_target"
        if not in_shell and _within(dst, "ehs_hil.cli"):
            found[(src, dst)] = "imports the command line"
        if _within(src, "sim_target") and _within(dst, "ehs_hil.session"):
            found[(src, dst)] = "the virtual drive imports the controller session"
        if not _within(src, "hil_testkit") and _within(dst, "hil_testkit"):
            found[(src, dst)] = "the product imports the test kit"
    return found


def _cycles(edges: set[tuple[str, str]]) -> list[list[str]]:
    """Strongly connected components of more than one unit (Tarjan)."""
    graph: dict[str, set[str]] = {}
    for src, dst in edges:
        a, b = _unit(src), _unit(dst)
        if a != b:
            graph.setdefault(a, set()).add(b)
            graph.setdefault(b, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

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
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_reader_sees_the_whole_source():
    # the rules below would pass vacuously on an empty or misread tree
    assert {"ehs_hil.session", "ehs_hil.cli.main", "sim_target.node"} <= set(MODULES)
    assert ("ehs_hil.cli.main", "ehs_hil") in EDGES  # from .. import __version__
    assert any(src == "sim_target.node" and _within(dst, "ehs_hil.protocol") for src, dst in EDGES)


def test_no_forbidden_import_direction():
    found = _violations()
    for edge, why in sorted(KNOWN.items()):
        print(f"known violation, allowed for now: {edge[0]} -> {edge[1]} ({why})")
    new = {edge: why for edge, why in found.items() if edge not in KNOWN}
    assert not new, "forbidden imports: " + "; ".join(f"{a} -> {b} ({why})" for (a, b), why in sorted(new.items()))
    stale = sorted(edge for edge in KNOWN if edge not in found)
    assert not stale, f"no longer imported, delete from KNOWN: {stale}"


def test_no_import_cycle_between_units():
    edges = EDGES - set(KNOWN)
    assert _cycles(edges) == []


def test_every_unit_imports_only_what_the_map_allows():
    found = []
    for src, dst in sorted(EDGES - set(KNOWN)):
        a, b = _unit(src), _unit(dst)
        if a == b or b == "ehs_hil" or not a.startswith("ehs_hil.") or a in ("ehs_hil.cli", "ehs_hil.__main__"):
            continue
        if a not in LAYERS:
            found.append(f"{a} (from {src}) is not in the map: add it to LAYERS and docs/architecture.md")
        elif b not in LAYERS[a]:
            found.append(f"{src} -> {dst}: {a} may not import {b} (LAYERS, docs/architecture.md)")
    assert not found, "; ".join(found)


def test_the_map_is_the_documented_one():
    doc = (ROOT / "docs" / "architecture.md").read_text()
    for unit in LAYERS:
        folder = unit.replace(".", "/")
        assert f"`{folder}/`" in doc or f"`{folder}.py`" in doc or f"{unit.rpartition('.')[2]}.py" in doc, unit


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({("ehs_hil.a", "ehs_hil.b.x"), ("ehs_hil.b.y", "ehs_hil.a")}) == [["ehs_hil.a", "ehs_hil.b"]]
    assert _cycles({("ehs_hil.a", "ehs_hil.b.x"), ("ehs_hil.b.y", "ehs_hil.c")}) == []


def test_each_rule_catches_its_violation():
    bad = {("ehs_hil.logs.reader", "sim_target.node"), ("ehs_hil.report.build", "ehs_hil.cli.report"),
           ("sim_target.drive", "ehs_hil.cli.run"), ("sim_target.node", "ehs_hil.session"),
           ("ehs_hil.protocol.codec", "hil_testkit.fuzz")}
    good = {("ehs_hil.cli.target", "sim_target.node"), ("ehs_hil.__main__", "ehs_hil.cli.main"),
            ("hil_testkit.fuzz", "sim_target.node"), ("sim_target.node", "ehs_hil.protocol")}
    assert set(_violations(bad | good)) == bad
