"""The import rules of docs/ARCHITECTURE.md, checked on the source with ``ast``.

Every ``import`` / ``from … import`` of pplkit and the CLI counts, at module level or inside
a function (a lazy import is still a dependency). Each module belongs to one *part* (a stage
package, the core modules, the CLI); :data:`ALLOWED` says which parts a part may import,
and a pplkit import that the table does not allow fails here with its file and line. No
two modules may import each other, directly or around a circle, function-level imports
included (a function-level import hides a circle; it does not break it); only imports under
``if TYPE_CHECKING:`` (never run) are left out of that check.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import re
from collections.abc import Iterable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# The parts, lowest first. "core": modules every stage may use (errors, env descriptions,
# the executor interface, sizes, data paths, the version).
CORE = {"pplkit._version", "pplkit.errors", "pplkit.envs", "pplkit.sizes", "pplkit.executor", "pplkit.data",
        "pplkit.distributions", "pplkit.threads", "pplkit.options", "pplkit.episodes", "pplkit.actions"}
STAGE_PACKAGES = ("storage", "oracle", "record", "render", "label", "audit", "export", "build", "teacher", "human")
ALLOWED: dict[str, set[str]] = {
    "core": {"core"},
    "storage": {"core", "storage"},
    "oracle": {"core", "storage", "oracle"},
    "record": {"core", "storage", "oracle", "record"},
    "render": {"core", "storage", "record", "render"},
    "label": {"core", "storage", "oracle", "record", "label"},
    "audit": {"core", "storage", "oracle", "record", "label", "export", "audit"},
    "export": {"core", "storage", "oracle", "record", "label", "export"},
    "loader": {"core", "storage", "loader"},
    "summary": {"core", "storage", "label", "summary"},
    "build": {"core", "storage", "oracle", "record", "render", "label", "export", "build"},
    "teacher": {"core", "storage", "oracle", "record", "label", "teacher"},
    "human": {"core", "storage", "oracle", "record", "label", "audit", "teacher", "human"},
    "root": {"core", "loader", "root"},
    "cli": {"core", "storage", "oracle", "record", "render", "label", "audit", "export", "loader", "summary", "build",
            "teacher", "human", "cli"},
}
# Third-party modules only one part may import: Ray stays behind the executor interface.
ONLY_IN = {"ray": {"pplkit.build.ray_executor"}}


@dataclasses.dataclass(frozen=True)
class Edge:
    """``source`` (a module) imports ``target`` at ``where`` (path:line).

    ``target`` is a module, or with ``maybe_attribute`` a name imported from one
    (``from pkg import name``: a submodule, or an attribute of ``pkg`` checked as ``pkg``).
    """

    source: str
    target: str
    where: str
    maybe_attribute: bool = False
    names: tuple[str, ...] = ()  # what a ``from target import …`` names (empty for ``import target``)
    type_only: bool = False  # under ``if TYPE_CHECKING:``: never imported when the code runs


def part(module: str) -> str:
    """The part a pplkit module belongs to (``pplkit.label.scores`` → ``label``)."""
    if module == "pplkit":
        return "root"
    if module in CORE:
        return "core"
    parts = module.split(".")
    if parts[0] != "pplkit":
        raise ValueError(module)
    if parts[1] == "cli":
        return "cli"
    if parts[1] in STAGE_PACKAGES:
        return parts[1]
    if parts[1] in ("loader", "summary"):
        return parts[1]
    raise AssertionError(f"{module} belongs to no part of docs/ARCHITECTURE.md: add it to the table")


def module_of(path: Path) -> str:
    """``pplkit/label/scores.py`` → ``pplkit.label.scores``; ``cli/build.py`` → ``pplkit.cli.build``."""
    rel = path.relative_to(ROOT).with_suffix("")
    names = list(rel.parts)
    if names[0] == "cli":
        names = ["pplkit", *names]
    if names[-1] == "__init__":
        names = names[:-1]
    return ".".join(names)


def source_files() -> list[Path]:
    return sorted([*(ROOT / "pplkit").rglob("*.py"), *(ROOT / "cli").glob("*.py")])


def imports_of(module: str, text: str, where: str = "<text>", is_package: bool = False) -> list[Edge]:
    """Every module ``text`` imports (absolute and relative; ``from pkg import sub`` names ``pkg.sub``)."""
    edges = []
    tree = ast.parse(text)
    type_only = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If) and _is_type_checking(node.test)
                 for stmt in node.body for n in ast.walk(stmt)}
    for node in ast.walk(tree):
        hidden = id(node) in type_only
        if isinstance(node, ast.Import):
            edges += [Edge(module, alias.name, f"{where}:{node.lineno}", type_only=hidden) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base[: len(base) - node.level + (1 if is_package else 0)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = tuple(alias.name for alias in node.names)
            edges.append(Edge(module, target, f"{where}:{node.lineno}", names=names, type_only=hidden))
            for alias in node.names:  # `from pplkit.label import scores` imports a submodule
                edges.append(Edge(module, f"{target}.{alias.name}", f"{where}:{node.lineno}", maybe_attribute=True,
                                  type_only=hidden))
    return edges


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


@functools.cache
def all_edges() -> tuple[list[Edge], set[str]]:
    files = source_files()
    modules = {module_of(p) for p in files}
    edges = []
    for path in files:
        module = module_of(path)
        text = path.read_text()
        edges += imports_of(module, text, str(path.relative_to(ROOT)), is_package=path.name == "__init__.py")
    return edges, modules


def violations(edges: Iterable[Edge], modules: set[str]) -> list[str]:
    """Every edge the rules forbid, as ``where: source imports target (rule)``."""
    out = []
    seen = set()  # one report per line and forbidden part (`from a.b import c` is two edges)
    for e in edges:
        top = e.target.split(".")[0]
        if top in ONLY_IN and e.source not in ONLY_IN[top]:
            out.append(f"{e.where}: {e.source} imports {top} (only {', '.join(sorted(ONLY_IN[top]))} may)")
        if top != "pplkit":
            continue
        target = e.target if e.target in modules else None
        if target is None:
            if not e.maybe_attribute:
                out.append(f"{e.where}: {e.source} imports {e.target}, which is not a module of pplkit")
            continue  # an attribute: the edge of the module it comes from is checked
        if target == "pplkit" and e.source != "pplkit":
            out.append(f"{e.where}: {e.source} imports the root package pplkit "
                       "(import the defining module: pplkit._version, pplkit.loader, …)")
            continue
        src, dst = part(e.source), part(target)
        if dst not in ALLOWED[src] and (e.where, dst) not in seen:
            seen.add((e.where, dst))
            out.append(f"{e.where}: {e.source} ({src}) imports {target} ({dst}); {src} may import {', '.join(sorted(ALLOWED[src]))}")
    return out


def part_graph(edges: Iterable[Edge], modules: set[str]) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for e in edges:
        target = e.target if e.target in modules else None
        if target is None:
            continue
        src, dst = part(e.source), part(target)
        if src != dst:
            graph.setdefault(src, set()).add(dst)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as a list of nodes (first = last), or ``None``."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def module_graph(edges: Iterable[Edge], modules: set[str]) -> dict[str, dict[str, str]]:
    """``source → {target: where}`` over pplkit's modules, function-level imports included.

    ``from pkg import sub`` (every name a submodule) depends on ``pkg.sub``, not on ``pkg``'s
    ``__init__`` (which Python has already begun when it reaches the submodule); imports
    under ``if TYPE_CHECKING:`` never run and are left out.
    """
    graph: dict[str, dict[str, str]] = {}
    for e in edges:
        if e.type_only or e.target not in modules or e.target == e.source:
            continue
        if e.names and all(f"{e.target}.{n}" in modules for n in e.names):
            continue  # only submodules are imported: their own edges count
        graph.setdefault(e.source, {}).setdefault(e.target, e.where)
    return graph


def import_circles(graph: dict[str, dict[str, str]]) -> list[list[str]]:
    """Every set of modules that import each other around a circle (strongly connected, 2 or more), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []

    def visit(node: str) -> None:  # Tarjan's algorithm
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(graph.get(node, {})):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            group = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                group.append(member)
                if member == node:
                    break
            if len(group) > 1:
                circles.append(sorted(group))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(circles)


def describe_circle(graph: dict[str, dict[str, str]], circle: list[str]) -> str:
    members = set(circle)
    links = [f"{a} → {b} ({where})" for a in circle for b, where in sorted(graph.get(a, {}).items()) if b in members]
    return "; ".join(links)


def test_every_import_follows_the_rules():
    edges, modules = all_edges()
    assert len(edges) > 200  # the scan sees the code (a broken scan would pass vacuously)
    assert violations(edges, modules) == []


def test_no_cycle_between_parts():
    edges, modules = all_edges()
    graph = part_graph(edges, modules)
    assert {"storage", "record", "label", "build", "cli"} <= set(graph)
    assert find_cycle(graph) is None
    assert find_cycle({p: allowed - {p} for p, allowed in ALLOWED.items()}) is None  # the table itself is layered


def test_no_import_circle_between_modules():
    edges, modules = all_edges()
    graph = module_graph(edges, modules)
    assert len(graph) > 100 and "pplkit.storage.views" in graph  # the scan sees the code
    assert "pplkit.oracle.config" in graph["pplkit.oracle.zoo"]  # a function-level import (zoo.py's read of a config)
    circles = import_circles(graph)
    assert circles == [], "import circles: " + " | ".join(describe_circle(graph, c) for c in circles)


def test_every_module_belongs_to_a_part():
    _, modules = all_edges()
    for module in modules:
        assert part(module) in ALLOWED


# --- the checker itself finds what it must (so the tests above can fail) ---

MODULES = {"pplkit", "pplkit._version", "pplkit.storage", "pplkit.storage.h5", "pplkit.storage.summary",
           "pplkit.label", "pplkit.label.analysis", "pplkit.record", "pplkit.record.recorder", "pplkit.cli",
           "pplkit.cli.app", "pplkit.oracle", "pplkit.oracle.zoo", "pplkit.build", "pplkit.build.builder",
           "pplkit.loader"}


@pytest.mark.parametrize("module, text, rule", [
    ("pplkit.storage.summary", "def f():\n    from pplkit.label.analysis import analyze_labels\n", "storage may import"),
    ("pplkit.record.recorder", "from pplkit.label import analysis\n", "record may import"),
    ("pplkit.oracle.zoo", "import pplkit.cli.app\n", "oracle may import"),
    ("pplkit.storage.h5", "from pplkit import __version__\n", "root package"),
    ("pplkit.loader", "from pplkit.record.recorder import x\n", "loader may import"),
    ("pplkit.label.analysis", "import ray\n", "only pplkit.build.ray_executor may"),
    ("pplkit.label.analysis", "from pplkit.nothing import x\n", "not a module of pplkit"),
])
def test_checker_reports_a_broken_rule(module, text, rule):
    found = violations(imports_of(module, text, "x.py"), MODULES)
    assert len(found) == 1 and rule in found[0] and found[0].startswith("x.py:")


def test_checker_allows_the_pipeline_direction():
    text = "from pplkit.storage.h5 import open_h5\nfrom pplkit.oracle.zoo import Zoo\nfrom pplkit._version import __version__\n"
    assert violations(imports_of("pplkit.record.recorder", text), MODULES) == []


def test_relative_imports_are_resolved():
    edges = imports_of("pplkit.label.analysis", "from ..storage import h5\nfrom . import x\n")
    assert {e.target for e in edges} >= {"pplkit.storage", "pplkit.storage.h5", "pplkit.label", "pplkit.label.x"}


def test_import_circles_are_found_through_function_level_imports():
    modules = {"pplkit.storage", "pplkit.storage.a", "pplkit.storage.b", "pplkit.storage.c", "pplkit.audit",
               "pplkit.audit.run", "pplkit.audit.stats"}
    edges = [*imports_of("pplkit.storage.a", "from pplkit.storage.b import x\n", "a.py"),
             *imports_of("pplkit.storage.b", "def f():\n    from pplkit.storage.a import y\n", "b.py"),
             *imports_of("pplkit.storage.c", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                             "    from pplkit.storage.a import z\n", "c.py"),
             *imports_of("pplkit.storage.a", "def g():\n    import pplkit.storage.c\n", "a.py")]
    graph = module_graph(edges, modules)
    assert graph["pplkit.storage.b"] == {"pplkit.storage.a": "b.py:2"}  # the function-level import counts
    assert "pplkit.storage.c" not in graph  # a TYPE_CHECKING import never runs
    assert import_circles(graph) == [["pplkit.storage.a", "pplkit.storage.b"]]
    assert "pplkit.storage.b → pplkit.storage.a (b.py:2)" in describe_circle(graph, ["pplkit.storage.a", "pplkit.storage.b"])
    # a package whose __init__ imports its run module, which imports a sibling submodule through the package: no circle
    package = [*imports_of("pplkit.audit", "from pplkit.audit.run import audit\n", "i.py", is_package=True),
               *imports_of("pplkit.audit.run", "from pplkit.audit import stats\n", "r.py")]
    assert import_circles(module_graph(package, modules)) == []
    assert import_circles(module_graph(
        [*package, *imports_of("pplkit.audit.run", "from pplkit.audit import AUDIT\n", "r.py")], modules)) == [
        ["pplkit.audit", "pplkit.audit.run"]]  # a name of the package itself: a circle


def test_cycles_are_found():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}}) is None


def test_stage_packages_name_entry_point_config_and_output():
    for package in ("oracle", "record", "label", "audit", "export", "build", "teacher", "human"):
        doc = ast.get_docstring(ast.parse((ROOT / "pplkit" / package / "__init__.py").read_text())) or ""
        for word in ("Entry point:", "Config:", "Output:"):
            assert word in doc, f"pplkit/{package}/__init__.py's docstring lacks {word!r}"
    doc = ast.get_docstring(ast.parse((ROOT / "pplkit" / "loader" / "__init__.py").read_text())) or ""
    assert all(word in doc for word in ("Entry point:", "Config:", "Output:"))


def test_architecture_doc_lists_the_table():
    text = (ROOT / "docs" / "ARCHITECTURE.md").read_text()
    for source, allowed in ALLOWED.items():
        row = re.search(rf"^\| `{source}` \| (.*) \|$", text, re.M)
        assert row is not None, f"docs/ARCHITECTURE.md has no row for {source}"
        listed = set(re.findall(r"`([a-z]+)`", row.group(1)))
        assert listed == allowed - {source}, f"docs/ARCHITECTURE.md's row of {source} differs from ALLOWED"


def test_pplkit_and_its_version_import_without_torch():
    import subprocess
    import sys

    code = "import sys, pplkit, pplkit.storage.h5; assert pplkit.load.__module__ == 'pplkit.loader'; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


OUTSIDE_DOCS = re.compile(r"\b(DESIGN|STYLE)\.md\b|§ ?\d")


def tracked_text_files() -> list[Path]:
    import subprocess

    names = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.split()
    return [ROOT / n for n in names if n.endswith((".py", ".md", ".toml", ".cfg", ".txt")) or n in ("Makefile", ".ci/run")]


@pytest.mark.skipif(not (ROOT / ".git").exists(), reason="needs the git checkout")
def test_no_file_cites_a_document_outside_the_repository():
    citing = set()
    for path in tracked_text_files():
        if path.is_file() and OUTSIDE_DOCS.search(path.read_text(errors="replace")):
            citing.add(str(path.relative_to(ROOT)))
    citing.discard("tests/test_architecture.py")  # the pattern itself
    assert not citing, f"cite docs/ instead: {sorted(citing)}"


@pytest.mark.skipif(not (ROOT / ".git").exists(), reason="needs the git checkout")
def test_every_docs_file_mentioned_exists():
    missing = set()
    for path in tracked_text_files():
        if path.is_file():
            for name in re.findall(r"\bdocs/([A-Z_]+\.md)\b", path.read_text(errors="replace")):
                if not (ROOT / "docs" / name).is_file():
                    missing.add(f"{path.relative_to(ROOT)}: docs/{name}")
    assert not missing, sorted(missing)
