"""The package's import graph (issue 23): no import circles, the model below everything that uses it.

The graph is read with ``ast`` from ``src/litevggt``: every ``import`` and ``from ... import`` at any
depth (imports inside functions count: a lazy import is still a dependency), resolved to the
package's own modules; importing a package's ``__init__`` is not an edge to its parent.
"""

from __future__ import annotations

import ast
from pathlib import Path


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


def test_no_import_circles():
    assert cycles(import_graph()) == []


# The layers, lowest first (../shared/design/layers.md): a module imports from its own layer or lower ones only.
# runtime.py holds what the commands share (exit codes, device choice, config loading) and imports only the
# configuration, so it sits with the model's configuration, below every command that uses it.
LAYERS = (
    ("geometry", ("litevggt.utils", "litevggt.validation")),
    ("model", ("litevggt.models", "litevggt.layers", "litevggt.heads", "litevggt.config", "litevggt.runtime")),
    ("method", ("litevggt.merge", "litevggt.quant")),
    ("engine", ("litevggt.lowmem", "litevggt.engine", "litevggt.distributed", "litevggt.costs")),
    ("build", ("litevggt.lite", "litevggt.checkpoint", "litevggt.weights", "litevggt.testing")),
    ("io and data", ("litevggt.io", "litevggt.data")),
    ("eval, train and tools", ("litevggt.eval", "litevggt.train", "litevggt.ba", "litevggt.viewer", "litevggt.bench")),
    ("command line", ("litevggt.cli", "litevggt.__main__")),
)


def layer_of(module: str) -> int | None:
    for i, (_, prefixes) in enumerate(LAYERS):
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return i
    return None


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    """Imports that point up the layers, and modules in no layer (the package root re-exports: exempt)."""
    out = []
    for m, deps in sorted(graph.items()):
        if m == "litevggt":
            continue
        lm = layer_of(m)
        if lm is None:
            out.append(f"{m}: in no layer")
            continue
        for d in sorted(deps):
            ld = layer_of(d)
            if ld is not None and ld > lm:
                out.append(f"{m} ({LAYERS[lm][0]}) -> {d} ({LAYERS[ld][0]})")
            elif lm == ld == 2 and m.split(".")[1] != d.split(".")[1]:
                out.append(f"{m} -> {d} (method and quantisation are siblings)")
    return out


def test_the_layer_check_finds_a_planted_upward_import():
    graph = {
        "litevggt.models.vggt": {"litevggt.lite", "litevggt.config"},
        "litevggt.merge.plan": {"litevggt.quant"},
        "litevggt.lite": {"litevggt.models.vggt"},
        "litevggt.stray": set(),
    }
    assert layer_violations(graph) == [
        "litevggt.merge.plan -> litevggt.quant (method and quantisation are siblings)",
        "litevggt.models.vggt (model) -> litevggt.lite (build)",
        "litevggt.stray: in no layer",
    ]


def test_layers_point_one_way():
    """The model imports nothing above it (no merging, engine, quantisation, loading or command line: they
    wrap it from outside), a method does not know where tokens live, and no library imports a command."""
    assert layer_violations(import_graph()) == []


def test_the_shared_command_line_module_imports_no_command():
    """runtime.py sits below every command line (reconstruct, train, eval, bench): it imports none."""
    graph = import_graph()
    assert not {
        d
        for d in graph["litevggt.runtime"]
        if d.startswith(("litevggt.cli", "litevggt.train", "litevggt.eval", "litevggt.bench"))
    }


def test_the_plan_pipeline_does_not_know_the_plug_in_methods():
    """merge/plan.py (ForwardPlans, the built-in methods) imports no plug-in method; merge/methods.py is
    the one module that maps a method to its planner."""
    graph = import_graph()
    assert "litevggt.merge.official" not in graph["litevggt.merge.plan"]
    users = sorted(m for m, deps in graph.items() if "litevggt.merge.official" in deps)
    assert users == ["litevggt.merge.methods"], users


def test_dir_shows_the_public_names_only():
    import importlib.metadata

    import litevggt

    names = dir(litevggt)
    assert not {"Any", "TYPE_CHECKING", "annotations", "importlib"} & set(names)
    for n in names:
        assert getattr(litevggt, n) is not None, n
    assert importlib.metadata.version("litevggt") == litevggt.__version__  # written once, read by the build
