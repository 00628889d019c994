"""The layered import graph (docs/architecture.md): a module imports only its own layer or
lower ones, and no import cycle, at module level or inside a function.

Layers, bottom-up::

    errors (errors, files, firstrun) -> models -> kernels (the compiled kernels) -> factors -> io
    -> solvers -> smoothing -> calibration / sim / evaluation / plots -> config -> pipeline
    -> api (api, results' table helpers, the package) -> cli

Read with ``ast`` (nothing is imported). ``from cablepose import __version__`` is allowed
everywhere (the package's ``__init__`` defines it before anything else).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "cablepose"
FACTORS = ROOT / "factors"

LAYERS = ["errors", "models", "kernels", "factors", "io", "solvers", "smoothing", "study", "config", "pipeline",
          "api", "cli"]

#: modules whose layer is not their package's
EXPLICIT = {
    "cablepose.errors": "errors", "cablepose.files": "errors", "cablepose.firstrun": "errors",
    "cablepose.parallel": "errors",
    "cablepose.solvers.kernels": "kernels", "cablepose.solvers.leverage": "kernels",
    "cablepose.solvers.uncertainty": "kernels", "cablepose.smoothing.chain_kernels": "kernels",
    "cablepose.smoothing.dynamics_kernels": "kernels",
    "cablepose.results": "solvers",
    "cablepose.evaluation": "study", "cablepose.plots": "study",
    "cablepose.config": "config", "cablepose.pipeline": "pipeline", "cablepose.api": "api", "cablepose": "api",
    "cablepose.__main__": "cli",
}
PACKAGE_LAYER = {"models": "models", "factors": "factors", "io": "io", "solvers": "solvers", "smoothing": "smoothing",
                 "calibration": "study", "sim": "study", "serve": "study", "cli": "cli"}

#: Upward or cycle-closing imports allowed for now (each justified in docs/architecture.md);
#: an import not listed here fails the test. Empty: the graph follows the layers.
KNOWN: set[tuple[str, str]] = set()


def module_files() -> dict[str, Path]:
    out = {}
    for p in SRC.rglob("*.py"):
        parts = list(p.relative_to(SRC.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    for p in FACTORS.glob("*.py"):
        out["cablepose.factors" + ("" if p.stem == "__init__" else "." + p.stem)] = p
    return out


def layer_of(module: str) -> str:
    if module in EXPLICIT:
        return EXPLICIT[module]
    parts = module.split(".")
    return PACKAGE_LAYER[parts[1]]


def imports(mods: dict[str, Path]) -> list[tuple[str, str, int]]:
    """(importer, imported module, line) for every ``cablepose`` import, module or function level."""
    edges = []
    for name, path in mods.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.module and not node.level:
                if node.module == "cablepose" and all(a.name == "__version__" for a in node.names):
                    continue
                targets = [f"{node.module}.{a.name}" for a in node.names if f"{node.module}.{a.name}" in mods]
                targets = targets or [node.module]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            for t in targets:
                while t not in mods and "." in t:
                    t = t.rsplit(".", 1)[0]
                if t in mods and t != name and t.startswith("cablepose"):
                    edges.append((name, t, node.lineno))
    return edges


def _cycles(nodes, edges) -> list[list[str]]:
    graph: dict[str, set[str]] = {n: set() for n in nodes}
    for a, b, _ in edges:
        graph[a].add(b)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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

    for v in graph:
        if v not in index:
            visit(v)
    return out


def _package_parent(a: str, b: str) -> bool:
    """A package's ``__init__`` re-exporting its own modules (``cablepose.io`` -> ``cablepose.io.logs``)."""
    return b.startswith(a + ".")


def test_no_upward_import():
    mods = module_files()
    bad = []
    for a, b, line in imports(mods):
        if (a, b) in KNOWN or _package_parent(a, b):
            continue
        if LAYERS.index(layer_of(b)) > LAYERS.index(layer_of(a)):
            bad.append(f"{mods[a].relative_to(ROOT)}:{line}: {a} ({layer_of(a)}) imports {b} ({layer_of(b)})")
    assert not bad, "upward imports:\n" + "\n".join(bad)


def test_no_import_cycle():
    mods = module_files()
    edges = [e for e in imports(mods) if (e[0], e[1]) not in KNOWN]
    cycles = _cycles(mods, edges)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_every_known_exception_is_still_an_import():
    edges = {(a, b) for a, b, _ in imports(module_files())}
    stale = sorted(k for k in KNOWN if k not in edges)
    assert not stale, f"remove from KNOWN (fixed): {stale}"


def test_the_checker_sees_an_upward_import_and_a_cycle():
    edges = [("cablepose.models.robot", "cablepose.cli.estimate", 1)]
    assert LAYERS.index(layer_of(edges[0][1])) > LAYERS.index(layer_of(edges[0][0]))
    cyc = _cycles(["a", "b", "c"], [("a", "b", 1), ("b", "c", 2), ("c", "a", 3)])
    assert cyc == [["a", "b", "c"]]
    assert _cycles(["a", "b"], [("a", "b", 1)]) == []
