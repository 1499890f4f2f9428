"""Shared test settings: CPU only, float32 as in production, XLA's CPU backend at optimisation
level 0, and one persistent XLA compilation cache for the whole run (made where pytest starts and
inherited by both xdist workers and the commands' subprocesses), so a program that several tests
(or a killed run and its resume) build is compiled once."""

import os
import tempfile

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# XLA's CPU backend at optimisation level 0, not its default 3, and without its MLIR fusion
# emitters (the elemental IR emitter instead), here and in every subprocess a test starts (the
# tests that set XLA_FLAGS for a subprocess add to it): the tests' programs are tiny, so building
# them, not running them, is most of the suite's CPU time, and level 0 emits and optimises their
# code least (test_train.py, test_api.py and test_evaluate.py: 179 CPU-s instead of 266 at level 1
# on the 2-core machine). Where a test's sweeps run long enough to repay level 1 (a grid of 10 runs
# of 2100 steps: 81 CPU-s at level 0, 38 at level 1) it is marked `optimised`, and the sweeps'
# programs compile at level 1 (JCPL_CPU_OPT_LEVEL, `xla_options`). Results differ from the
# defaults' in the last bits; no test compares across levels.
_TEST_XLA_FLAGS = {"xla_backend_optimization_level": "0", "xla_cpu_use_fusion_emitters": "false"}
for _flag, _value in _TEST_XLA_FLAGS.items():
    if _flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --{_flag}={_value}").strip()
os.environ.setdefault("JCPL_COMPILE_CACHE", tempfile.mkdtemp(prefix="jcpl-test-xla-"))

import jax  # noqa: E402  (after JAX_PLATFORMS, which jax reads when imported)

jax.config.update("jax_compilation_cache_dir", os.environ["JCPL_COMPILE_CACHE"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # every compile, as the commands

from jcpl_jax import cli  # noqa: E402

cli.tune_gc()  # the collector as the commands tune it: most of a worker's CPU is tracing programs

# The test files in the order the two workers take them, the longest first (a greedy longest-first
# schedule: no long file is left for the end while the other worker idles). One worker's seconds on
# the 2-core CI machine: mjx ~195, faults 190, multiprocess 185, reproduce 175, train 120, context
# features 85, render 80, reliability 60, notebooks 50, agent 35, program cache 30, sharding 27,
# metrics 24, evaluate 22, custom env 22; every other file under 20. (`--dist loadfile` sorts files
# by their number of tests unless `--no-loadscope-reorder`.) Files not named keep their collection
# order after these.
_LONGEST_FIRST = ("test_mjx.py", "test_faults.py", "test_multiprocess.py", "test_reproduce.py", "test_train.py",
                  "test_context_features.py", "test_render.py", "test_reliability.py", "test_notebooks.py",
                  "test_agent.py", "test_program_cache.py", "test_sharding.py", "test_metrics.py", "test_evaluate.py",
                  "test_custom_env.py", "test_readme.py", "test_packaging.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a file's tests stay in order


def _optimised(marked: bool):
    """JCPL_CPU_OPT_LEVEL=1 while `marked` (the sweeps' programs at XLA's level 1, in this process
    and in the subprocesses it starts), else as it was."""
    if not marked or os.environ.get("JCPL_CPU_OPT_LEVEL"):
        yield
        return
    os.environ["JCPL_CPU_OPT_LEVEL"] = "1"
    try:
        yield
    finally:
        del os.environ["JCPL_CPU_OPT_LEVEL"]


@pytest.fixture(scope="module", autouse=True)
def _optimised_module(request):
    """A module marked `optimised` (`pytestmark`): its fixtures' and tests' sweeps at level 1."""
    yield from _optimised(request.node.get_closest_marker("optimised") is not None)


@pytest.fixture(autouse=True)
def _optimised_test(request):
    """A test marked `optimised`: its sweeps at level 1."""
    yield from _optimised(request.node.get_closest_marker("optimised") is not None)


_PROGRAMS = os.environ.get("JCPL_TEST_PROGRAMS") != "0"


def _programs_between_tests() -> None:
    from jcpl_jax.running import program_cache

    if _PROGRAMS:
        program_cache.enable(os.path.join(os.environ["JCPL_COMPILE_CACHE"], program_cache.SUBDIR))
    else:
        program_cache.disable()


_programs_between_tests()  # the first module's fixtures come before any test's


@pytest.fixture(autouse=True)
def _program_cache(request):
    """The program cache (`program_cache`) in the run's compilation cache, as the commands have it,
    so a program any test, module fixture or subprocess compiled is loaded untraced (a tiny
    Pendulum sweep traces and lowers its programs for ~7 s of host time on the 2-core CPU): on
    between tests (where module fixtures are set up) and in each test, except one that counts
    traces (`traces` marker) or that monkeypatches: a patch can change a program without changing
    the source its key is made from. JCPL_TEST_PROGRAMS=0 keeps it off throughout (an A/B of the
    suite's time)."""
    from jcpl_jax.running import program_cache

    if "monkeypatch" in request.fixturenames or request.node.get_closest_marker("traces"):
        program_cache.disable()
    else:
        _programs_between_tests()
    yield
    _programs_between_tests()
