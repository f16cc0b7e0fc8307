"""Test configuration: float64 by default (float32 paths are tested with explicit dtypes).

Under pytest-xdist (``-n 2``) each worker is pinned to its own core before JAX starts its
runtime, so XLA sizes its thread pool to one thread and the workers do not oversubscribe
the CPU (two multi-threaded XLA processes on two cores slow each other far more than 2x).
"""

import functools
import os
import shutil
from pathlib import Path

#: XLA CPU's code generator for the suite: the legacy elemental emitters instead of the fusion
#: emitters. Compiling is ~75 % of the suite's time, and on the robot's 10-step rollout (float32,
#: one core, AMD EPYC VM) this cuts the forward / gradient / forward-mode compiles from 12.5 /
#: 75 / 31 s to 9.4 / 57 / 21 s and runs them in 64 / 337 / 142 against 46 / 328 / 192 ms (the
#: same operations, other machine code; ``experiments/README.md``). The library keeps XLA's
#: default. An ``XLA_FLAGS`` that names the option itself wins
#: (``--xla_cpu_use_fusion_emitters=true`` runs the suite on the default code generator).
_EMITTERS = "--xla_cpu_use_fusion_emitters"
if _EMITTERS not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_EMITTERS}=false".strip()

_worker = os.environ.get("PYTEST_XDIST_WORKER", "")
if _worker.startswith("gw") and hasattr(os, "sched_setaffinity"):
    _cores = sorted(os.sched_getaffinity(0))
    if len(_cores) > 1:
        os.sched_setaffinity(0, {_cores[int(_worker[2:]) % len(_cores)]})

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
# Compiled programs shared between tests (and the two workers) by their HLO: a test that builds
# the same computation as an earlier one (the same trainer with another seed, a resumed run)
# reuses its executable instead of compiling again. Per session, so a run never reads a stale
# cache (TRIPOD_TEST_CACHE names a folder to keep between runs, for local development).
_SESSION = os.getppid() if _worker else os.getpid()  # the pytest main process
_CACHE = os.environ.get("TRIPOD_TEST_CACHE") or os.path.join(
    os.environ.get("TMPDIR", "/tmp"), f"tripod-jax-cache-{_SESSION}")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

#: Compiler options of a program that a test runs once or a few times, a derivative check
#: above all: LLVM at -O0 (XLA's HLO passes are unchanged). Compiling such a program is most of
#: its test's time and running it a few milliseconds: the block-on-incline derivative's test
#: took 115 s at the default level and 76 s with its forward-mode program at -O0 (one core,
#: AMD EPYC VM). Not for programs that iterate (fits, training, long rollouts): at -O0 the
#: clamped beam's 0.6 s of CG iterations ran 8× longer and the sysid tests 1.8×.
ONCE = {"xla_backend_optimization_level": 0}

#: ``@pytest.mark.compile_bound``: every program the test compiles is built with JAX's
#: ``jax_disable_most_optimizations`` (LLVM at -O0, as ``ONCE``, and LLVM's expensive passes
#: off), for a test whose programs come from library code (an env's step, the eval CLI's
#: rollouts) and run a few steps. Fixtures of a wider scope are set up before it, on the
#: default level; a jitted function the test compiles keeps its -O0 program in memory for a
#: later test calling it with the same shapes. On 24 such tests, one core each, the whole
#: process at -O0 took 330 s against 455 s (``experiments/README.md``).
COMPILE_BOUND = "compile_bound"

#: The per-program override back to XLA's default code generator (see ``_EMITTERS``).
DEFAULT_CODEGEN = {"xla_cpu_use_fusion_emitters": True}

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference" / "sofa_tripod"


#: The default run's longest test files (minutes each, the round's `--durations` in
#: experiments/README.md), longest first: collected first, and in the default run xdist
#: (``--dist loadfile``) hands them out in that order (:func:`pytest_configure`), so the small
#: files fill the two workers' ends; by their number of tests, xdist's own order, one worker
#: sat idle for the last 60 s. Scheduling only: a stale entry costs time, never a result.
LONGEST_FIRST = ("fem/test_contact.py", "train/test_train.py", "envs/test_envs.py",
                 "sysid/test_design.py", "train/test_sweep.py", "fem/test_smooth_contact.py",
                 "fem/test_diagnostics.py", "fem/test_pipeline.py", "fem/test_elasticity.py",
                 "sysid/test_fit.py")


def pytest_configure(config):
    """In the default run (``-m 'not slow'``) xdist keeps the collection order of the files.
    The slow tier keeps xdist's order by number of tests: there one file (sysid's fits, 6
    tests, 11 minutes) is most of the time, and handed out last it ran alone (986 s against
    691 s)."""
    if config.option.markexpr == "not slow" and hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    """Collect the :data:`LONGEST_FIRST` files first, in that order (the rest after them, as
    collected; a file's tests stay together and in order)."""
    tests = Path(__file__).resolve().parent
    rank = {str(tests / f): i for i, f in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(str(item.path), len(rank)))


@pytest.fixture(autouse=True)
def _compile_bound_programs(request):
    """See :data:`COMPILE_BOUND`; the flag's earlier value (``JAX_DISABLE_MOST_OPTIMIZATIONS``
    may set it for the whole run) is restored however the test ends."""
    if request.node.get_closest_marker(COMPILE_BOUND) is None:
        yield
        return
    before = jax.config.values["jax_disable_most_optimizations"]
    jax.config.update("jax_disable_most_optimizations", True)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", before)


@pytest.fixture(scope="session")
def reference_dir():
    """The study's SOFA assets; tests using them skip cleanly when ../shared is absent."""
    if not (REFERENCE / "robot_50mm.vtk").exists():
        pytest.skip(f"study reference assets not found at {REFERENCE}")
    return REFERENCE


@pytest.fixture(scope="session")
def jit_once():
    """``jax.jit`` for a program a test runs once or a few times (see ``ONCE``)."""
    return functools.partial(jax.jit, compiler_options=ONCE)


class DefaultCodegen:
    """A stand-in for the ``jax`` module inside one library module (``monkeypatch.setattr(mod,
    "jax", DefaultCodegen())``) whose ``jax.jit`` programs then compile on XLA's default code
    generator (``DEFAULT_CODEGEN``): for a check whose numbers depend on it beyond rounding.
    The module's jits must be top-level ones (JAX takes compiler options only there)."""

    options = DEFAULT_CODEGEN

    def __getattr__(self, name):
        return getattr(jax, name)

    @staticmethod
    def jit(fun, *args, compiler_options=None, **kwargs):
        options = {**DEFAULT_CODEGEN, **(compiler_options or {})}
        return jax.jit(fun, *args, compiler_options=options, **kwargs)


@pytest.fixture(scope="session")
def jit_running():
    """``jax.jit`` on XLA's default code generator (``DEFAULT_CODEGEN``), for a program whose
    running, not compiling, is its test's time (thousands of CG iterations on a large mesh)."""
    return functools.partial(jax.jit, compiler_options=DEFAULT_CODEGEN)


@pytest.fixture(scope="session")
def default_codegen():
    """:class:`DefaultCodegen`, to put in place of a library module's ``jax``."""
    return DefaultCodegen()


@pytest.fixture(scope="session")
def smooth_robot():
    """The robot scene on the smooth floor contact (float32), settled once per worker."""
    import jax.numpy as jnp

    from tripod.robot.scenes import study_floor, tripod_scene

    return tripod_scene("tripod_coarse", floor=study_floor(model="smooth"), dtype=jnp.float32)


def pytest_sessionfinish(session, exitstatus):
    """Remove this session's compilation cache (the main process, after the workers)."""
    if not _worker and not os.environ.get("TRIPOD_TEST_CACHE"):
        shutil.rmtree(_CACHE, ignore_errors=True)
