"""The package's import graph (issue 23): no import circles, the model below everything that uses it.

The graph is read with ``ast`` from ``src/litevggt``: every ``import`` and ``from ... import`` at any
depth (imports inside functions count: a lazy import is still a dependency), resolved to the
package's own modules; importing a package's ``__init__`` is not an edge to its parent.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "litevggt"


def import_graph(root: Path = SRC) -> dict[str, set[str]]:
    mods: dict[str, Path] = {}
    for f in root.rglob("*.py"):
        rel = f.relative_to(root.parent).with_suffix("")
        mods[".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)] = f
    inits = {n for n, f in mods.items() if f.name == "__init__.py"}
    graph: dict[str, set[str]] = {}
    for name, f in mods.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = name.split(".") if f.name == "__init__.py" else name.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                deps.update(m for m in [mod, *(f"{mod}.{a.name}" for a in node.names)] if m in mods)
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names if a.name in mods)
        graph[name] = {d for d in deps if d != name and d not in inits}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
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
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def test_the_cycle_finder_finds_a_planted_cycle(tmp_path):
    """The checker itself can fail: a package with a lazy a -> b -> a import is reported."""
    pkg = tmp_path / "litevggt"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from .sub import b\n")
    (pkg / "sub" / "b.py").write_text("from ..a import f\n")
    (pkg / "c.py").write_text("from . import a\n")
    assert cycles(import_graph(pkg)) == [["litevggt.a", "litevggt.sub.b"]]


# One circle remains after this round (issue 23): VGGT.from_pretrained -> builder -> lite -> VGGT. When it
# is gone this strict xfail fails, and the marker must go.
@pytest.mark.xfail(strict=True, reason="one import circle remains: models.vggt -> builder -> lite -> models.vggt "
                   "(VGGT.from_pretrained calls the builder; issue 23)")
def test_no_import_circles():
    assert cycles(import_graph()) == []


def test_only_the_known_circles_remain():
    """Until the xfail above is fixed, no new circle may appear."""
    known = [["litevggt.builder", "litevggt.lite", "litevggt.models.vggt"]]
    assert cycles(import_graph()) == known


MODEL = ("litevggt.models", "litevggt.layers", "litevggt.heads")
ABOVE_MODEL = ("litevggt.merge", "litevggt.lowmem", "litevggt.distributed", "litevggt.quant", "litevggt.cli",
               "litevggt.runtime", "litevggt.train", "litevggt.eval", "litevggt.builder", "litevggt.checkpoint",
               "litevggt.lite")


def test_the_model_imports_nothing_above_it_but_the_known_exceptions():
    """The model layer (models/, layers/, heads/) imports no merging, engine, quantisation or command
    line module; what remains: VGGT.enable_low_memory builds a LowMemoryConfig (models.vggt -> lowmem) and
    VGGT.from_pretrained calls the builder (models.vggt -> builder)."""
    graph = import_graph()
    bad = sorted((m, d) for m, deps in graph.items() if m.startswith(MODEL)
                 for d in deps if d.startswith(ABOVE_MODEL))
    assert bad == [("litevggt.models.vggt", "litevggt.builder"), ("litevggt.models.vggt", "litevggt.lowmem")]


def test_the_shared_command_line_module_imports_no_command():
    """runtime.py sits below every command line (reconstruct, train, eval, bench): it imports none."""
    graph = import_graph()
    assert not {d for d in graph["litevggt.runtime"] if d.startswith(("litevggt.cli", "litevggt.train",
                                                                     "litevggt.eval", "litevggt.bench"))}


def test_the_plan_pipeline_does_not_know_the_plug_in_methods():
    """merge/plan.py (ForwardPlans, the built-in methods) imports no plug-in method; merge/methods.py is
    the one module that maps a method to its planner."""
    graph = import_graph()
    assert "litevggt.merge.official" not in graph["litevggt.merge.plan"]
    users = sorted(m for m, deps in graph.items() if "litevggt.merge.official" in deps)
    assert users == ["litevggt.merge.methods"], users
