"""The layout's promises, checked on the source: no import cycles (hidden ones included), no library
module importing the command line, imports of the project's own modules at module level only, and
modules of a size a reader can hold."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cilqg", "scenarios", "montecarlo")
MAX_LINES = 520


def _modules():
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _resolve(name, level, current, is_package):
    if level == 0:
        return name
    base = current.split(".") if is_package else current.split(".")[:-1]
    base = base[:len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def _project_imports(module, path):
    """``[(imported module, lineno, at_module_level)]`` of the project's own modules."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    is_package = path.name == "__init__.py"
    top = set(id(n) for n in tree.body)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(node.module or "", node.level, module, is_package)
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        else:
            continue
        for name in names:
            while name and name not in MODULES:
                name = name.rpartition(".")[0]
            if name and name != module:
                found.append((name, node.lineno, id(node) in top))
    return found


GRAPH = {m: _project_imports(m, p) for m, p in MODULES.items()}


def test_no_import_cycles():
    graph = {m: sorted({d for d, _, _ in deps}) for m, deps in GRAPH.items()}
    index, low, stack, on_stack, cycles, counter = {}, {}, [], set(), [], [0]

    def strongconnect(v):  # Tarjan's strongly connected components
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                strongconnect(w)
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
                cycles.append(sorted(comp))

    for v in graph:
        if v not in index:
            strongconnect(v)
    # a package importing its own submodules (``from . import x`` in __init__) is not a cycle
    # unless a submodule imports the package back; that case is in the graph too
    assert cycles == []


def test_no_library_module_imports_the_command_line():
    offenders = [(m, d, line) for m, deps in GRAPH.items() if not m.startswith("montecarlo.cli")
                 for d, line, _ in deps if d.startswith("montecarlo.cli")]
    assert offenders == []


def test_project_modules_are_imported_at_module_level():
    # lazy imports hide the dependency graph; only heavy third-party packages are imported lazily
    inner = [(m, d, line) for m, deps in GRAPH.items() for d, line, top in deps if not top]
    assert inner == []


def test_the_planner_and_the_scenarios_do_not_know_the_framework():
    up = [(m, d) for m, deps in GRAPH.items() if m.split(".")[0] in ("cilqg", "scenarios")
          for d, _, _ in deps if d.startswith("montecarlo")]
    assert up == []


@pytest.mark.parametrize("module", sorted(MODULES))
def test_module_size(module):
    lines = MODULES[module].read_text(encoding="utf-8").count("\n")
    assert lines <= MAX_LINES, f"{module}: {lines} lines; split it by job"


def test_every_kernel_compiles_through_the_projects_decorator():
    """Every numba kernel of the planner is compiled by `cilqg.jit.njit` (cached, numpy's error
    model), not by a ``numba.njit`` of its own: a division's zero test or a missing cache would
    come back unnoticed in one module."""
    import importlib

    from numba.core.caching import FunctionCache
    from numba.core.registry import CPUDispatcher

    kernels = {}
    for name in MODULES:
        if name.startswith("cilqg.") and name != "cilqg.jit":
            module = importlib.import_module(name)
            kernels.update({f"{name}.{k}": v for k, v in vars(module).items()
                            if isinstance(v, CPUDispatcher) and v.__module__ == name})
    assert len(kernels) > 50
    wrong = sorted(k for k, v in kernels.items()
                   if v.targetoptions.get("error_model") != "numpy" or not isinstance(v._cache, FunctionCache))
    assert not wrong, f"compiled without cilqg.jit.njit: {wrong}"
