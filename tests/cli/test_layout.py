"""The house rules, checked: no import circle inside ``tripod``, no arrow from a lower layer to
a higher one, imports at module top (outside ``tripod/cli/__init__.py``'s quiet brax import),
one list of parameter names, and the suite's ``compile_bound`` marker."""

import ast
import dataclasses
import inspect
import os
from pathlib import Path

import jax
import pytest

import tripod
from tripod import fem, sysid
from tripod.fem.types import PARAM_NAMES

ROOT = Path(tripod.__file__).parent
#: layer of each subpackage (a module may import its own layer and lower ones)
LAYERS = {"paths": 0, "fem": 1, "robot": 2, "envs": 3, "sysid": 3, "train": 4, "cli": 5}
#: ``python -m tripod.<job>`` entry points: they only hand over to their command
ENTRY_POINTS = {"tripod.eval", "tripod.sim", "tripod.bench", "tripod.sweep", "tripod.mesh",
                "tripod.train.__main__", "tripod.sysid.__main__"}


def _modules():
    out = {}
    for f in sorted(ROOT.rglob("*.py")):
        parts = f.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = ast.parse(f.read_text(encoding="utf-8"))
    return out


def _imports(mods, name, tree, top_only=False):
    nodes = tree.body if top_only else ast.walk(tree)
    for n in nodes:
        if isinstance(n, ast.ImportFrom) and n.module and n.module.startswith("tripod"):
            for a in n.names:  # ``from tripod.fem import contact`` imports tripod.fem.contact
                sub = f"{n.module}.{a.name}"
                yield sub if sub in mods else n.module
        elif isinstance(n, ast.Import):
            yield from (a.name for a in n.names if a.name.startswith("tripod"))


def _layer(mod):
    parts = mod.split(".")
    return LAYERS.get(parts[1]) if len(parts) > 1 else None


def test_no_import_circles_and_no_upward_arrows():
    mods = _modules()
    graph = {m: {t for t in _imports(mods, m, tree) if t in mods and t != m}
             for m, tree in mods.items()}
    upward = [(m, t) for m, ts in graph.items() for t in ts if m not in ENTRY_POINTS
              and _layer(m) is not None and _layer(t) is not None and _layer(t) > _layer(m)]
    assert not upward, f"imports from a lower layer to a higher one: {upward}"
    # a package's __init__ importing its own modules is not a circle; module → module is
    inits = {m for m in mods if (ROOT.parent / m.replace(".", "/") / "__init__.py").exists()}
    graph = {m: {t for t in ts if t not in inits} for m, ts in graph.items() if m not in inits}
    state, cycles = {}, []

    def visit(u, stack):
        state[u] = 1
        stack.append(u)
        for v in sorted(graph.get(u, ())):
            if state.get(v) == 1:
                cycles.append(stack[stack.index(v):] + [v])
            elif v in graph and v not in state:
                visit(v, stack)
        stack.pop()
        state[u] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])
    assert not cycles, f"import circles: {cycles}"


def test_imports_sit_at_module_top():
    inner = []
    for name, tree in _modules().items():
        top = set(map(id, tree.body))
        for n in ast.walk(tree):
            if isinstance(n, (ast.Import, ast.ImportFrom)) and id(n) not in top:
                if name == "tripod.cli":  # the quiet brax import (see its docstring)
                    continue
                inner.append(f"{name}:{n.lineno}")
    assert not inner, f"function-local imports: {inner}"


def test_parameter_names_have_one_source():
    fields = [f.name for f in dataclasses.fields(fem.Params) if f.name != "gravity"]
    assert list(PARAM_NAMES) == fields
    assert set(fields) <= set(inspect.signature(fem.Params.create).parameters)
    assert set(sysid.PARAM_SPACE) == set(PARAM_NAMES) | set(sysid.NUISANCE)


@pytest.mark.compile_bound
def test_a_compile_bound_test_compiles_with_most_optimizations_off():
    """tests/conftest.py's fixture sets JAX's flag for the test (its programs then compile at
    LLVM -O0) ..."""
    assert jax.config.values["jax_disable_most_optimizations"] is True


def test_and_the_next_test_compiles_with_them_on_again():
    """... and puts it back after it (as the run started: off unless
    ``JAX_DISABLE_MOST_OPTIMIZATIONS`` says so)."""
    run_wide = os.environ.get("JAX_DISABLE_MOST_OPTIMIZATIONS", "").lower() in (
        "y", "yes", "t", "true", "on", "1")  # what JAX reads as true
    assert jax.config.values["jax_disable_most_optimizations"] is run_wide
