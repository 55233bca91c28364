"""The package layout stays true: each part imports only the parts below it, nothing imports in a
cycle (also not from inside a function), and no module reaches for another module's private names.

The rules (docs/architecture.md, "Layout"):

=========  ===================================================  ======================================
part       modules                                               may import
=========  ===================================================  ======================================
core       pipeline/{__init__,config,config_schema,artifacts,    core
           errors,log,locks}.py
mapping    pipeline/mapping/ (RAVEL stages + build)              core, mapping
sim        pipeline/sim/ (worlds, renders, perturbations)        core, sim
evaluate   pipeline/evaluate/                                    core, mapping, evaluate
replay     pipeline/replay/ (BPL, BASS, baselines, sources)      core, mapping, sim, replay
report     pipeline/report/                                      every part but entry
entry      pipeline/{cli,__main__,demo}.py                       everything
=========  ===================================================  ======================================

The check reads the source with :mod:`ast` (nothing is imported), so it also sees imports placed
inside functions, and ``TYPE_CHECKING`` blocks count like any other import.
"""

from __future__ import annotations

import ast
import shutil
from dataclasses import dataclass
from pathlib import Path

import networkx as nx
import pytest

ROOT = Path(__file__).resolve().parents[1]

CORE = {"pipeline", "pipeline.config", "pipeline.config_schema", "pipeline.artifacts", "pipeline.errors"}
CORE |= {"pipeline.log", "pipeline.locks"}
ENTRY = {"pipeline.cli", "pipeline.__main__", "pipeline.demo"}
PARTS = ("mapping", "sim", "evaluate", "replay", "report")
ALLOWED: dict[str, set[str]] = {
    "core": {"core"},
    "mapping": {"core", "mapping"},
    "sim": {"core", "sim"},
    "evaluate": {"core", "mapping", "evaluate"},
    "replay": {"core", "mapping", "sim", "replay"},
    "report": {"core", "mapping", "sim", "evaluate", "replay", "report"},
    "entry": {"core", "mapping", "sim", "evaluate", "replay", "report", "entry"},
}


@dataclass(frozen=True)
class Import:
    source: str  # importing module
    target: str  # imported module (a submodule when the imported name is one)
    names: tuple[str, ...]  # names taken from the target ('' for a plain import)
    line: int


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def part_of(module: str) -> str:
    if module in CORE:
        return "core"
    if module in ENTRY:
        return "entry"
    pieces = module.split(".")
    if len(pieces) > 1 and pieces[1] in PARTS:
        return pieces[1]
    raise AssertionError(f"{module} belongs to no part of the layout: add it to a part in tests/test_layout.py")


def scan(root: Path) -> tuple[set[str], list[Import], dict[str, set[str]]]:
    """Modules of ``root/pipeline``, every import between them, and the module aliases of each module."""
    files = sorted((root / "pipeline").rglob("*.py"))
    modules = {module_name(root, f) for f in files}
    imports: list[Import] = []
    aliases: dict[str, set[str]] = {}
    for f in files:
        mod = module_name(root, f)
        package = mod if f.name == "__init__.py" else mod.rpartition(".")[0]
        tree = ast.parse(f.read_text(), filename=str(f))
        local: set[str] = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if not target.startswith("pipeline"):
                    continue
                for a in node.names:
                    sub = f"{target}.{a.name}"
                    if sub in modules:  # `from pipeline.replay import bpl`: the submodule
                        imports.append(Import(mod, sub, ("",), node.lineno))
                        local.add(a.asname or a.name)
                    else:
                        imports.append(Import(mod, target, (a.name,), node.lineno))
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("pipeline"):
                        imports.append(Import(mod, a.name, ("",), node.lineno))
                        if a.asname:
                            local.add(a.asname)
        aliases[mod] = local
        for node in ast.walk(tree):  # alias._private, with alias an imported pipeline module
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.value.id in local
                and node.attr.startswith("_")
                and not node.attr.startswith("__")
            ):
                imports.append(Import(mod, f"<alias {node.value.id}>", (node.attr,), node.lineno))
    return modules, imports, aliases


def violations(root: Path) -> list[str]:
    """Every breach of the layering, cycle and private-name rules under ``root/pipeline``."""
    modules, imports, _ = scan(root)
    out: list[str] = []
    graph = nx.DiGraph()
    graph.add_nodes_from(modules)
    for imp in imports:
        where = f"{imp.source} (line {imp.line})"
        private = [n for n in imp.names if n.startswith("_") and not n.startswith("__")]
        if private and imp.target != imp.source:
            out.append(f"{where}: uses private {', '.join(private)} of {imp.target}")
        if imp.target.startswith("<alias"):
            continue
        if imp.target not in modules:
            out.append(f"{where}: imports {imp.target}, which is not a module of the package")
            continue
        src, dst = part_of(imp.source), part_of(imp.target)
        if dst not in ALLOWED[src]:
            out.append(f"{where}: {src} imports {dst} ({imp.target}); {src} may import {sorted(ALLOWED[src])}")
        if imp.target != imp.source:
            graph.add_edge(imp.source, imp.target)
    for cycle in nx.simple_cycles(graph):
        out.append("import cycle: " + " -> ".join([*cycle, cycle[0]]))
    return out


def test_the_package_keeps_its_layout() -> None:
    found = violations(ROOT)
    assert not found, "\n".join(found)


def test_every_module_has_a_part() -> None:
    modules, _, _ = scan(ROOT)
    parts = {m: part_of(m) for m in modules}
    assert {p for p in parts.values()} == set(ALLOWED)
    assert parts["pipeline.mapping.prune"] == "mapping" and parts["pipeline.replay.bpl"] == "replay"


def _copy_package(tmp_path: Path) -> Path:
    shutil.copytree(ROOT / "pipeline", tmp_path / "pipeline", ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


def _append(path: Path, text: str) -> None:
    path.write_text(path.read_text() + text)


@pytest.mark.parametrize(
    ("module", "statement", "expected"),
    [
        # mapping must not know about replay, even from inside a function
        ("mapping/ingest.py", "def _probe():\n    from pipeline.replay import bpl\n", "mapping imports replay"),
        ("mapping/prune.py", "from pipeline.sim.worlds import World\n", "mapping imports sim"),
        ("artifacts.py", "from pipeline.mapping.build import main as _m\n", "core imports mapping"),
        ("sim/worlds.py", "from pipeline.evaluate import metrics\n", "sim imports evaluate"),
        ("replay/bpl.py", "from pipeline.report import figures\n", "replay imports report"),
        # a cycle inside one part: transition <- bpl, and now transition -> bpl
        ("replay/transition.py", "def _late():\n    from pipeline.replay.bpl import BPLFilter\n", "import cycle"),
        # private names of another module, imported or reached through a module alias
        ("replay/plan.py", "from pipeline.replay.bpl import _hidden\n", "uses private _hidden"),
        ("report/timings.py", "from pipeline.replay import bpl\nX = bpl._hidden\n", "uses private _hidden"),
    ],
)
def test_a_forbidden_import_is_caught(tmp_path: Path, module: str, statement: str, expected: str) -> None:
    root = _copy_package(tmp_path)
    assert violations(root) == []
    _append(root / "pipeline" / module, "\n" + statement)
    found = violations(root)
    assert any(expected in v for v in found), found
