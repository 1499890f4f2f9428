"""The program cache (`jcpl_jax.program_cache`): a second sweep of the same shape neither traces nor
lowers its programs and gives the same bits; what a program is made of is in its key; a damaged
entry is deleted and the program built afresh; an executable JAX's own cache served is stored only
on platforms where it serializes whole (GPUs), not on the CPU; a program that calls LAPACK (as
MJX's do) runs when a fresh process loads it."""

import dataclasses
import json
import os

import jax
import numpy as np
import pytest

from jcpl_jax.config import EncoderConfig, RunConfig, SACConfig
from jcpl_jax.running import sweep as sweep_lib
from jcpl_jax.running import driver, program_cache, programs


# sizes no other test uses, so that JAX's persistent cache, shared by the tests, does not hold these
# programs at first and they are really compiled (only those are stored)
TINY = RunConfig(env="pendulum", method="jcpl", steps=400, log_every=100, eval_episodes=1,
                 sac=SACConfig(batch_size=8, learning_starts=150, hidden_sizes=(13, 11)),
                 encoder=EncoderConfig(context_list_size=3, identification_steps=20))


@pytest.fixture
def cache(tmp_path):
    assert jax.config.jax_persistent_cache_min_compile_time_secs == 0  # every compile in JAX's cache
    program_cache.enable(str(tmp_path / "programs"))
    yield tmp_path / "programs"
    program_cache.disable()


def _sweep(config, seeds=(0, 1)):
    sweep = sweep_lib.make_sweep(config, ["jcpl"], list(seeds))
    trainer = programs.Trainer(config, static_method=sweep_lib.specialised(sweep))  # as `train` builds it
    sweep = sweep_lib.for_trainer(config, ["jcpl"], list(seeds), trainer)
    result = driver.run_sweep(trainer, sweep, progress=False, eval_episodes=config.eval_episodes)
    scores = trainer.compiled_evaluator(config.eval_episodes, sweep.runs + sweep.padding)
    return trainer, result, scores


def _bits(result):
    return jax.tree.leaves((result.metrics, result.identification_loss, result.state.agent.params))


def test_a_second_sweep_loads_its_programs_untraced_and_a_damaged_entry_is_built_afresh(cache):
    first, a, _ = _sweep(TINY)
    assert first.traces["learn_chunk"] == 1 and first.traces["warmup"] == 1
    entries = sorted(cache.glob("*.pkl"))
    assert len(entries) == 4  # init, warm-up, learning chunk, evaluator
    second, b, evaluator = _sweep(TINY)
    assert second.traces == {}  # nothing traced, not even the env step
    for x, y in zip(_bits(a), _bits(b)):
        np.testing.assert_array_equal(x, y)
    assert isinstance(evaluator, jax.stages.Compiled) and sorted(cache.glob("*.pkl")) == entries  # none new
    for entry in entries:
        entry.write_bytes(entry.read_bytes()[:100])  # as a foreign or truncated file would be
    third, c, _ = _sweep(TINY)
    assert third.traces["learn_chunk"] == 1  # built again: traced, lowered, compiled (by JAX's cache)
    for x, y in zip(_bits(a), _bits(c)):
        np.testing.assert_array_equal(x, y)
    assert list(cache.glob("*.pkl")) == []  # the damaged entries deleted; JAX's cache's executables not stored


def test_what_makes_a_program_is_in_its_key_and_the_fields_no_program_reads_are_not(cache, monkeypatch):
    state = jax.ShapeDtypeStruct((2, 3), np.float32)
    key = lambda config, one_shot=False: programs.Trainer(config)._program_key(("learn_chunk", 2), (state,), one_shot)
    base = key(TINY)
    assert key(dataclasses.replace(TINY, out="elsewhere", seed=7, seeds=3, method="hidden", eval_episodes=5)) == base
    assert key(dataclasses.replace(TINY, sac=dataclasses.replace(TINY.sac, actor_lr=1e-4))) != base
    assert key(dataclasses.replace(TINY, steps=500)) != base
    assert key(TINY, one_shot=True) != base
    assert programs.Trainer(TINY)._program_key(("learn_chunk", 2), (jax.ShapeDtypeStruct((2, 4), np.float32),),
                                               False) != base
    for how_it_runs in ("JCPL_FAULT", "JCPL_COMPILE_NICE", "JCPL_PEER_TIMEOUT_S"):  # change no program
        monkeypatch.setenv(how_it_runs, "5")
    assert key(TINY) == base
    for what_it_compiles in ("JCPL_THREEFRY_KERNEL=off", "JCPL_CPU_OPT_LEVEL=1"):
        name, value = what_it_compiles.split("=")
        monkeypatch.setenv(name, value)
        assert key(TINY) != base, name
        monkeypatch.delenv(name)
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_fast_math=false")
    assert key(TINY) != base
    monkeypatch.undo()
    monkeypatch.setattr(program_cache, "_source", lambda: "another version of jcpl_jax")
    assert key(TINY) != base


def test_the_fields_left_out_of_the_keys_leave_the_programs_as_they_are():
    """Every field of `programs.NOT_IN_PROGRAMS` changed at once: a traced-method Trainer lowers its
    init and learning chunk (the warm-up's env step and buffer are the chunk's) for the same sweep
    to the same text (what makes a program changes it, the critic's learning rate here)."""
    other = dataclasses.replace(TINY, out="elsewhere", seed=7, seeds=3, method="hidden", eval_episodes=5)
    assert set(programs.NOT_IN_PROGRAMS) == {"out", "seed", "seeds", "method", "eval_episodes"}
    faster = dataclasses.replace(TINY, sac=dataclasses.replace(TINY.sac, critic_lr=0.5))

    def lowered(config):
        trainer = programs.Trainer(config)
        sweep = sweep_lib.for_trainer(config, ["jcpl", "hidden"], [0], trainer)
        inputs = sweep_lib.init_inputs(trainer, sweep)
        state = trainer.abstract_state(inputs)
        i32 = jax.ShapeDtypeStruct((), np.int32)
        return [trainer.init.lower(*inputs).as_text(), trainer.learn_chunk.lower(state, i32, i32).as_text()]

    base = lowered(TINY)
    assert lowered(other) == base
    assert lowered(faster)[1] != base[1]


_SPHERES = """<mujoco><worldbody><geom type="plane" size="1 1 .1"/>{}</worldbody></mujoco>"""
_BALL = '<body pos="0 0 {}"><freejoint/><geom type="sphere" size=".1"/></body>'


def test_an_mjx_state_has_the_same_key_in_every_process_and_its_static_arrays_are_in_it():
    # MJX's Contact keeps static arrays in wrappers that print as their address: keyed by
    # str(treedef), Ant's learning chunk and warm-up missed the cache in every new process
    mujoco = pytest.importorskip("mujoco")
    from mujoco import mjx
    from mujoco.mjx._src.dataclasses import _NumPyArrayHashWrapper

    one = mujoco.MjModel.from_xml_string(_SPHERES.format(_BALL.format(0.5)))
    two = mujoco.MjModel.from_xml_string(_SPHERES.format(_BALL.format(0.5) + _BALL.format(1.0)))
    key = lambda tree: program_cache.key("learn_chunk", "owner", tree, False, None)
    first, again = mjx.make_data(one), mjx.make_data(one)  # equal data, wrappers at other addresses
    assert "at 0x" in str(jax.tree.structure(first))  # what made the old key change
    assert key(first) == key(again)
    assert key(mjx.make_data(two)) != key(first)
    same, other = (program_cache._stable(_NumPyArrayHashWrapper(np.array(v, np.int32))) for v in ([0, 1], [0, 2]))
    assert same == program_cache._stable(_NumPyArrayHashWrapper(np.array([0, 1], np.int32))) and same != other


def test_a_served_executable_is_stored_only_where_it_loads_whole_and_each_process_keeps_its_own(cache, monkeypatch):
    compiled = jax.jit(lambda x: x * 2).lower(np.float32(1)).compile()

    def served_by_jax_cache():
        jax.monitoring.record_event("/jax/compilation_cache/cache_hits")
        return compiled, None
    assert program_cache.get("k1", served_by_jax_cache, jax.devices()[:1]) is compiled
    assert not program_cache.exists("k1")  # on the CPU
    monkeypatch.setattr(program_cache, "SERVED_SERIALIZE_WHOLE", frozenset({jax.devices()[0].platform}))
    assert program_cache.get("k3", served_by_jax_cache, jax.devices()[:1]) is compiled
    assert program_cache.exists("k3")  # on a platform that serializes it whole (GPUs)
    monkeypatch.undo()
    assert program_cache.get("k2", lambda: (compiled, None), jax.devices()[:1]) is compiled
    assert program_cache.exists("k2")
    loaded = program_cache.get("k2", lambda: pytest.fail("compiled again"), jax.devices()[:1])
    assert float(loaded(np.float32(3))) == 6.0
    state = jax.ShapeDtypeStruct((2, 3), np.float32)
    key = lambda: programs.Trainer(TINY)._program_key(("learn_chunk", 2), (state,), False)
    first = key()
    monkeypatch.setattr(jax, "process_count", lambda: 2)
    assert program_cache.directory() == str(cache) and key() == first
    monkeypatch.setattr(jax, "process_index", lambda: 1)  # process 1 of a job keeps entries of its own
    assert key() != first


@pytest.mark.parametrize("flags, on", [([], True), (["--no-compile-cache"], False)])
def test_the_commands_keep_programs_beside_jax_s_cache_unless_told_not_to(flags, on, tmp_path, monkeypatch):
    from jcpl_jax import cli, train

    settings = {}
    monkeypatch.setattr(jax.config, "update", lambda name, value: settings.__setitem__(name, value))
    parser = train._parser()
    cli.launch(parser.parse_args(["--compile-cache", str(tmp_path)] + flags), parser)
    try:
        assert program_cache.directory() == (str(tmp_path / "programs") if on else None)
        assert settings.get("jax_compilation_cache_dir") == (str(tmp_path) if on else None)
    finally:
        program_cache.disable()


def test_compile_threads_take_the_nice_value_asked_for_and_the_driver_keeps_its_own(cache, monkeypatch):
    import concurrent.futures
    import threading

    own = lambda: os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    driver = own()
    for asked, expected in (("", driver), ("0", driver), ("7", max(7, driver)), ("19", 19)):
        monkeypatch.setenv("JCPL_COMPILE_NICE", asked)
        with concurrent.futures.ThreadPoolExecutor(1, initializer=programs._compile_thread_priority) as pool:
            assert pool.submit(own).result() == expected, asked
    assert own() == driver
    state = jax.ShapeDtypeStruct((2, 3), np.float32)
    key = lambda: programs.Trainer(TINY)._program_key(("learn_chunk", 2), (state,), False)
    base = key()
    monkeypatch.setenv("JCPL_COMPILE_NICE", "7")
    assert key() == base  # the same programs: the setting is not in their key


_LAPACK_PROGRAM = r"""
import sys
import jax, jax.numpy as jnp, numpy as np
from jcpl_jax.running import program_cache
program_cache.enable(sys.argv[1])
a = np.eye(4, dtype=np.float32) * 2 + 0.5
# a Cholesky and a solve: LAPACK's kernels on the CPU, as MJX's constraint solver calls them
build = lambda: (jax.jit(lambda a: jnp.linalg.solve(jnp.linalg.cholesky(a), jnp.ones(4))).lower(a).compile(), None)
program = program_cache.get("lapack", build, jax.devices()[:1])
print(repr(float(program(a).sum())))
"""


def test_a_commands_process_freezes_its_imports_once_and_collects_young_objects_less_often():
    """`cli.launch` tunes the garbage collector once per process (`cli.tune_gc`): checked in a fresh
    process, since this one's conftest tuned it already."""
    import subprocess
    import sys

    code = ("import gc, json; from jcpl_jax import cli, train; p = train._parser(); "
            "a = p.parse_args(['--no-compile-cache']); counts = [(gc.get_threshold()[0], gc.get_freeze_count())]; "
            "cli.launch(a, p); counts.append((gc.get_threshold()[0], gc.get_freeze_count())); "
            "objects = [[] for _ in range(1000)]; cli.launch(a, p); "
            "counts.append((gc.get_threshold()[0], gc.get_freeze_count())); print(json.dumps(counts))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    (t0, frozen0), (t1, frozen1), (t2, frozen2) = json.loads(out.stdout)
    assert (t0, frozen0) == (700, 0)  # Python's defaults before
    assert t1 == t2 == 10_000 and frozen1 > 10_000  # the imports' objects frozen
    assert frozen2 <= frozen1  # the second launch froze nothing more (not the 1000 new lists)


def test_a_program_calling_lapack_runs_when_a_fresh_process_loads_it(tmp_path):
    """The first process compiles and stores the program; the second loads it and never lowers a
    LAPACK op, which is where JAX binds those kernels (unbound, the call segfaults: every MJX body's
    programs on the CPU did, on a second run of the same command)."""
    import subprocess
    import sys

    # JAX's persistent cache is off in these processes, so the first compiles the program itself
    # (on the CPU only such an executable is stored)
    runs = [subprocess.run([sys.executable, "-c", _LAPACK_PROGRAM, str(tmp_path)], capture_output=True, text=True,
                           timeout=120) for _ in range(2)]
    assert [r.returncode for r in runs] == [0, 0], runs[1].stderr[-2000:]
    assert len(list(tmp_path.glob("*.pkl"))) == 1  # the second process loaded it, compiled nothing
    assert runs[0].stdout == runs[1].stdout
