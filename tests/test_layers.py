"""The package's layers: imports go one way, with no cycles, and none hide in functions.

Each module has a layer; a module may import only from its own layer or below. The CLI
alone imports lazily (start-up time); elsewhere an import inside a function is either a
named optional dependency or a moved name's compatibility hook.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import vrirl

ROOT = Path(vrirl.__file__).parent

# Lowest first: the method's equations and data, models, fitting and data sources, the
# surgical application, experiments, figures, the command line.
LAYERS: dict[str, int] = {
    "vrirl.equations": 0,
    "vrirl.config": 0,
    "vrirl.checks": 0,
    "vrirl.clustering": 0,
    "vrirl.device": 0,
    "vrirl.result": 0,
    "vrirl.report": 0,
    "vrirl.interrupts": 0,
    "vrirl.backups": 0,
    "vrirl.mdp": 0,
    "vrirl.demos": 0,
    "vrirl.memory": 0,
    "vrirl.extras": 0,
    "vrirl.native": 0,
    "vrirl.activations": 0,
    "vrirl.motion": 1,
    "vrirl.solvers": 1,
    "vrirl.metrics": 1,
    "vrirl.dynamics": 1,
    "vrirl.factored": 1,
    "vrirl.parallel": 1,
    "vrirl.checkpoint": 1,
    "vrirl.transitions": 2,
    "vrirl.estimate": 2,
    "vrirl.vr": 2,
    "vrirl.fit": 3,
    "vrirl.baselines": 3,
    "vrirl.envs": 3,
    "vrirl.datasets": 3,
    # gymnasium, seals, imitation and Minari adapters: models, demonstrations and rewards in
    # and out. Their libraries are optional extras, imported when an adapter is called by
    # vrirl.extras.require (importlib, so no import statement hides in a function).
    "vrirl.interop": 3,
    "vrirl.continuous": 3,  # the first release's import paths, re-exported
    "vrirl.distributed": 3,
    "vrirl.surgical": 4,
    "vrirl.experiments": 5,
    "vrirl.plots": 6,
    "vrirl.cli": 7,
    "vrirl.__main__": 7,
    "vrirl": 8,  # the public API re-exports
}
COMPAT = {"vrirl.continuous", "vrirl.distributed"}
# Imports inside functions outside the CLI, each for a stated reason.
ALLOWED_INNER = {
    ("vrirl.mdp", "from_scipy"),  # scipy.sparse only for the converter that needs it
    ("vrirl.experiments.bench", "__getattr__"),  # a moved figure's old name, lazily
}


def _module(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer(module: str) -> int:
    best = max((k for k in LAYERS if module == k or module.startswith(k + ".")), key=len)
    return LAYERS[best]


def _module_level(node: ast.AST):
    """The nodes under ``node`` that run on import (function bodies skipped): the graph
    of what importing a module imports."""
    for child in ast.iter_child_nodes(node):
        if not isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            yield child
            yield from _module_level(child)


def _graph() -> tuple[dict[str, set[str]], list[tuple[str, str]]]:
    modules = {_module(p): p for p in ROOT.rglob("*.py")}
    edges: dict[str, set[str]] = {m: set() for m in modules}
    inner = []
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        for node in _module_level(tree):
            if isinstance(node, ast.ImportFrom) and node.module and not node.level:
                targets = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            edges[name] |= {t for t in targets if t in modules and t != name}
        for fn in ast.walk(tree):
            if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                if any(isinstance(n, ast.Import | ast.ImportFrom) for n in ast.walk(fn)):
                    inner.append((name, fn.name))
    return edges, inner


def test_no_import_cycles():
    edges, _ = _graph()
    state: dict[str, int] = {}

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for t in edges[m]:
            assert state.get(t) != 1, "import cycle: " + " -> ".join([*path, m, t])
            if t not in state:
                visit(t, [*path, m])
        state[m] = 2

    for m in edges:
        if m not in state:
            visit(m, [])


def test_imports_go_down_the_layers():
    edges, _ = _graph()
    upward = [(m, t) for m, ts in edges.items() for t in ts if _layer(t) > _layer(m)]
    assert not upward, f"modules importing a higher layer: {sorted(upward)}"
    compat = [(m, t) for m, ts in edges.items() for t in ts if t in COMPAT and m != "vrirl"]
    assert not compat, f"the old import paths are for users only: {sorted(compat)}"


def test_imports_inside_functions_only_in_the_cli():
    _, inner = _graph()
    hidden = [(m, f) for m, f in inner if not m.startswith("vrirl.cli")]
    assert set(hidden) <= ALLOWED_INNER, sorted(set(hidden) - ALLOWED_INNER)


def test_building_the_command_line_loads_no_learning_toolkit():
    code = (
        "import sys; from vrirl.cli import build_parser; build_parser(); "
        "print(sorted(m for m in ('matplotlib', 'sklearn') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_the_grid_command_loads_neither_scipy_nor_sklearn(tmp_path):
    # A plain IRL run needs neither (several intentions' matching does): about 2 CPU s.
    code = (
        "import sys; from vrirl.cli import main; "
        f"main(['grid', '--dims', '2', '--size', '4', '--objects', '2', '--trajectories', "
        f"'50', '--length', '3', '--steps', '2', '--quiet', '--out', {str(tmp_path)!r}]); "
        "print(sorted(m for m in ('scipy', 'sklearn') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_importing_the_library_loads_no_plotting_or_learning_toolkits():
    code = (
        "import sys, vrirl; "
        "print(sorted(m for m in ('matplotlib', 'sklearn', 'scipy') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
