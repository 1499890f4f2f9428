"""A sweep's compiled programs: Algorithm 1 (`loop.Loop`) and 2 (`evaluation`) vmapped over the
runs, sharded over the devices (`parallel.RunsAxis`), compiled ahead of time in background threads
and kept in the program cache (`program_cache`), each build on the timeline (`timeline`).

`Trainer` is what the driver (`driver.run_sweep`) runs: `init`, `warmup`, `learn_chunk` and the
evaluators. `validate` checks a config before anything is written.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import os
import threading
from typing import Callable

import jax
import jax.numpy as jnp

from jcpl_jax import envs
from jcpl_jax.config import RunConfig
from jcpl_jax.algorithm import agent as agent_lib
from jcpl_jax.algorithm import methods
from jcpl_jax.algorithm.loop import Budget, Loop, make_budget, RunState
from jcpl_jax.algorithm.methods import Method
from jcpl_jax.running import program_cache, timeline, xla_options
from jcpl_jax.running.parallel import RunsAxis


def _compile_thread_priority() -> None:
    """A compile thread's start: below the driver's priority where JCPL_COMPILE_NICE asks (Linux
    gives each thread its own nice value; 0, the default, changes nothing)."""
    nice = xla_options.compile_nice()
    if nice and hasattr(os, "setpriority"):
        me = threading.get_native_id()  # never above the priority it started with (that needs privilege)
        os.setpriority(os.PRIO_PROCESS, me, max(nice, os.getpriority(os.PRIO_PROCESS, me)))


_COMPILER: list[concurrent.futures.ThreadPoolExecutor] = []  # made on first use, never at import
_COMPILER_LOCK = threading.Lock()


def compiler() -> concurrent.futures.ThreadPoolExecutor:
    """The process's compile threads (XLA compiles on the host and releases the GIL: programs
    compile in parallel, and beside the device's training of the sweep before)."""
    with _COMPILER_LOCK:
        if not _COMPILER:
            _COMPILER.append(concurrent.futures.ThreadPoolExecutor(
                max_workers=max(2, min(8, os.cpu_count() or 2)), thread_name_prefix="jcpl-compile",
                initializer=_compile_thread_priority))
        return _COMPILER[0]


def _shapes(tree) -> tuple:
    return tuple((x.shape, x.dtype) for x in jax.tree.leaves(tree))


# RunConfig fields no program reads, blanked in the programs' keys: the run folder; the seeds (their
# keys, and how many runs, are arguments); the method's label (a specialised method is in the key on
# its own, a traced one is an argument); the evaluation episodes (in the evaluator's own key). So a
# sweep that differs from an earlier one only in these loads its programs.
NOT_IN_PROGRAMS = {"out": "", "seed": 0, "seeds": 1, "method": "", "eval_episodes": 0}


class Trainer:
    """The compiled programs of one env and configuration; runs (methods, seeds) are data.

    `static_method`: the one method every run of the sweeps will use, specialised into the
    program (what it never uses is not computed); None keeps the method traced, so one program
    serves sweeps that mix methods.
    """

    def __init__(self, config: RunConfig, static_method: Method | None = None,
                 runs_axis: RunsAxis | None = None):
        self.config = config
        self.static_method = None if static_method is None else methods.specialise(static_method)
        self.runs = RunsAxis() if runs_axis is None else runs_axis  # devices the runs are spread over
        self.env = envs.from_config(config)
        self.contexts = self.env.contexts
        self.budget = make_budget(config, self.contexts)
        self.agent = agent_lib.AgentDef.for_env(self.env, config.sac, config.encoder)
        self.loop = Loop(config, self.env, self.agent, self.budget, static_method)
        self.traces = self.loop.traces  # how often each program was traced (tests assert 1)
        self.init = jax.jit(self.runs.map(self.loop.init, (True, True, True)))
        self.warmup = jax.jit(self.runs.map(self.loop.warmup, (True,)), donate_argnums=0)
        self.learn_chunk = jax.jit(self.runs.map(self.loop.learn_chunk, (True, False, False)), donate_argnums=0)
        self._evaluators: dict[tuple, Callable] = {}  # (eval episodes, hold_latent) -> jitted evaluator
        self._compiled: dict[tuple, concurrent.futures.Future] = {}
        self._init_traces: dict[tuple, jax.stages.Traced] = {}
        self._init_infos: dict[tuple, RunState] = {}  # init's result shapes per input shape
        self._lock = threading.Lock()
        # what the programs are made of besides their arguments' shapes (`program_cache`)
        self._fingerprint = program_cache.fingerprint(dataclasses.replace(config, **NOT_IN_PROGRAMS), self.static_method,
                                                      [str(d) for d in self.runs.devices], _env_code(config.env, self.env))

    def resolved(self) -> dict:
        """The values the config leaves to the env (0 or NaN: "the env's"), as this run uses them."""
        cs = self.contexts
        return {"num_envs": self.budget.num_envs, "target_entropy": self.agent.target_entropy,
                "context_feature": cs.feature, "default_context": cs.default,
                "train_contexts": list(cs.train), "eval_contexts": list(cs.eval),
                "iterations": self.budget.iterations, "warmup_iterations": self.budget.warmup_iters}

    # ---- compilation, ahead of time and in the background --------------------------------------
    # XLA compiles on the host and releases the GIL: programs compile in parallel threads, and a
    # driver can compile the next sweep's programs while the device trains this one.

    def _compile(self, key: tuple, jitted, *args, one_shot: bool = False, trace=None) -> concurrent.futures.Future:
        """`one_shot`: a program run once that shares no traced function with the others
        (`xla_options.lowering`): init and the evaluator, not the warm-up, which shares the env step
        with the learning chunk (a second trace of it would cost Ant ~3 s). `trace`: a function
        giving the program's `Traced` (init's, traced once for its shapes too), compiled instead
        of `jitted(*args)`."""
        with self._lock:
            if key not in self._compiled:
                self._compiled[key] = compiler().submit(self._build, key, jitted, args, one_shot, trace)
            return self._compiled[key]

    def _program_key(self, key: tuple, args, one_shot: bool) -> str:
        return program_cache.key(repr(key), self._fingerprint, args, one_shot, xla_options.compiler_options())

    def _build(self, key: tuple, jitted, args, one_shot: bool, trace=None):
        """The compiled program, from the program cache if it holds it (no trace, no lowering),
        else traced, lowered, compiled (and stored there)."""
        def build():
            if trace is None:
                return xla_options.compile(jitted, *args, one_shot=one_shot), None
            traced = trace()
            return xla_options.compile(traced, one_shot=one_shot), traced.out_info
        k = self._program_key(key, args, one_shot)
        with timeline.span(f"{self.config.env}: {key[0]} program",
                           source="program cache" if program_cache.exists(k) else "compiled"):
            return program_cache.get(k, build, self.runs.devices)

    def abstract_state(self, init_inputs) -> RunState:
        """Shapes (and shardings) of the sweep's RunState, for `init_inputs` (`sweep.init_inputs`)."""
        return self.runs.abstract(self._init_info(init_inputs))

    def _init_info(self, init_inputs) -> RunState:
        """init's result shapes: from its program's cache entry (which then serves the compile:
        init is neither traced nor lowered), else from its trace."""
        shapes = _shapes(init_inputs)
        rows = int(jax.tree.leaves(init_inputs)[0].shape[0])
        with self._lock:
            if shapes in self._init_infos:
                return self._init_infos[shapes]
        hit = None if ("init", rows) in self._compiled else program_cache.load(
            self._program_key(("init", rows), init_inputs, True), self.runs.devices)
        if hit is not None and hit[1] is not None:
            done = concurrent.futures.Future()
            done.set_result(hit[0])
            with self._lock:
                self._compiled.setdefault(("init", rows), done)
            info = hit[1]
        else:
            info = self._init_trace(init_inputs).out_info
        with self._lock:
            return self._init_infos.setdefault(shapes, info)

    def _init_trace(self, init_inputs) -> jax.stages.Traced:
        """init traced once per input shape, in its lowering context: the state's shapes and init's
        compile both come from this trace (Pendulum's init: one trace instead of two, ~0.5 s of
        host time each on the 2-core CPU)."""
        key = _shapes(init_inputs)
        with self._lock:
            if key not in self._init_traces:
                with xla_options.lowering(one_shot=True):
                    self._init_traces[key] = self.init.trace(*init_inputs)
            return self._init_traces[key]

    def start_compiling(self, init_inputs, eval_episodes: int = 0, eval_rows: int = 0,
                        interventions: bool = False) -> dict:
        """Starts compiling every program a sweep with these inputs runs (`init`, `warmup`,
        `learn_chunk`, with `eval_episodes` the evaluator for `eval_rows` runs, and with
        `interventions` the held-latent evaluator for the sweep's runs), each in its own thread;
        returns name -> Future of the compiled program. Compiles each once per shape."""
        rows = int(jax.tree.leaves(init_inputs)[0].shape[0])
        state = self.abstract_state(init_inputs)
        i32 = jax.ShapeDtypeStruct((), jnp.int32)
        if not all(program_cache.exists(self._program_key((name, rows), (state, *extra), False))
                   for name, extra in (("warmup", ()), ("learn_chunk", (i32, i32)))):
            self._trace_env_step(state)
        out = {"init": self._compile(("init", rows), self.init, *init_inputs, one_shot=True,
                                     trace=lambda: self._init_trace(init_inputs)),
               "warmup": self._compile(("warmup", rows), self.warmup, state),
               "learn_chunk": self._compile(("learn_chunk", rows), self.learn_chunk, state, i32, i32)}
        if eval_episodes:
            out["evaluate"] = self._evaluator_future(eval_episodes, eval_rows or rows, state)
        if eval_episodes and interventions:
            out["evaluate-held"] = self._evaluator_future(eval_episodes, rows, state, hold_latent=True)
        return out

    def _trace_env_step(self, state: RunState) -> None:
        """Traces the instances' step here, before the programs that call it trace in parallel
        threads: each then finds it in jit's cache (Ant: the learning chunk's trace 4.4-5.1 s ->
        1.3-1.4 s of host time on the 2-core CPU, where it held the GIL the compiles wait on)."""
        one = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), state)  # one run
        n = self.budget.num_envs
        self.loop.step_envs.trace(one.env, jax.ShapeDtypeStruct((n, self.env.action_size), jnp.float32),
                              one.contexts, jax.ShapeDtypeStruct((n,) + one.key.shape, one.key.dtype))

    def _evaluator_future(self, episodes: int, rows: int, state: RunState | None = None, hold_latent: bool = False):
        from jcpl_jax.algorithm import evaluation

        key = ("evaluate-held" if hold_latent else "evaluate", episodes, rows)
        with self._lock:
            if key in self._compiled:  # started before (`start_compiling`): no shapes to trace again
                return self._compiled[key]
        if (episodes, hold_latent) not in self._evaluators:
            self._evaluators[episodes, hold_latent] = jax.jit(evaluation.make_evaluator(
                self.env, self.agent, episodes, self.config.encoder.context_list_size,
                static_method=self.static_method, runs_axis=self.runs, hold_latent=hold_latent))
        leaf = lambda x: jax.ShapeDtypeStruct((rows,) + x.shape[1:], x.dtype)
        if state is None:
            state = jax.eval_shape(self.init, *self._example_inputs(rows))  # shapes only: no trace kept
        params, method = jax.tree.map(leaf, state.agent.params), jax.tree.map(leaf, state.method)
        contexts = jax.ShapeDtypeStruct((len(self.contexts.eval),) + self.contexts.shape, jnp.float32)
        held = jax.ShapeDtypeStruct((rows, len(self.contexts.eval), self.agent.encoder_cfg.latent_size), jnp.float32)
        sharded = self.runs.abstract((params, method, jax.ShapeDtypeStruct((rows, 2), jnp.uint32),
                                      jax.ShapeDtypeStruct((rows,), jnp.bool_)) + ((held,) if hold_latent else ()))
        return self._compile(key, self._evaluators[episodes, hold_latent],
                             sharded[0], sharded[1], contexts, *sharded[2:], one_shot=True)

    def _example_inputs(self, rows: int):
        method = methods.make_method("hidden", self.contexts)
        return (methods.stack([method] * rows),
                jnp.zeros((rows, self.budget.num_partitions) + self.contexts.shape, jnp.float32),
                jnp.zeros((rows, 2), jnp.uint32))

    def compiled_evaluator(self, episodes: int, rows: int, hold_latent: bool = False):
        """The compiled evaluator for `rows` runs (compiling it now, unless it was started before);
        `hold_latent`: the one that acts on given latents (`evaluation.make_evaluator`)."""
        return self._evaluator_future(episodes, rows, hold_latent=hold_latent).result()


# ---- checks of a config before anything runs --------------------------------------------------

MAX_ITERATIONS = 2**31 - 1  # iteration indices are int32 inside the programs


def _env_code(name: str, env) -> str:
    """What a registered env's programs are made of beyond the config: its class's source (a
    built-in env's code is this package's version, which the program cache keys already); where
    the source cannot be read, a value of this process alone, so its programs are never reused."""
    if not envs.registered(name):
        return ""
    import inspect
    import uuid

    try:
        return f"{type(env).__module__}.{type(env).__qualname__}:{inspect.getsource(type(env))}{env!r}"
    except (OSError, TypeError):
        return uuid.uuid4().hex


def validate(config: RunConfig) -> None:
    """Checks everything the run will need before anything is written (raises ValueError)."""
    if config.env not in envs.REGISTRY:
        raise ValueError(f"unknown environment {config.env!r}; valid names: {', '.join(envs.REGISTRY)}")
    env = envs.from_config(config)
    name, options = methods.parse_label(config.method, encoder_grad=config.encoder_grad,
                                        predictive_variant=config.predictive_variant,
                                        explicit_context=config.explicit_context)
    methods.make_method(name, env.contexts, **options)
    budget = make_budget(config, env.contexts)
    if budget.iterations * budget.updates_per_iter > MAX_ITERATIONS:
        raise ValueError(f"--steps {config.steps} x --updates-per-step {config.updates_per_step} is too large "
                         f"(more than {MAX_ITERATIONS} gradient updates per run)")
    check_memory(config, budget, env, config.seeds)


def device_memory_bytes() -> int:
    """Memory this process's devices can hold together: the GPUs' limits, or the host's RAM on a CPU
    (each process of a multi-process job asks only its own devices)."""
    devices = jax.local_devices()
    stats = [d.memory_stats() or {} for d in devices]
    if all("bytes_limit" in s for s in stats):
        return int(sum(s["bytes_limit"] for s in stats))
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def check_memory(config: RunConfig, budget: Budget, env, runs: int) -> None:
    """Refuses a sweep whose replay and update working set cannot fit the device."""
    o, a = env.observation_size, env.action_size
    replay_bytes = budget.num_partitions * budget.capacity * (2 * o + a + 3) * 4
    h, b = config.encoder.context_list_size, config.sac.batch_size
    widest = max(config.sac.hidden_sizes + config.encoder.encoder_hidden_sizes)
    update_bytes = b * (h * (2 * o + a + widest) + 16 * widest) * 4 * 3  # activations + their gradients
    widths = (o + a + 3,) + tuple(config.sac.hidden_sizes) + (2 * a,)
    weights = sum(x * y for x, y in zip(widths[:-1], widths[1:]))
    param_bytes = weights * 5 * 4 * 4  # actor + 2 critics + 2 targets; params, 2 Adam moments, gradient
    local = math.ceil(runs / jax.process_count())  # the runs this process holds
    need = local * (replay_bytes + update_bytes + param_bytes)
    have = device_memory_bytes()
    if need > 0.9 * have:
        raise ValueError(f"{local} run(s) per process need about {need / 2**30:.1f} GiB (replay "
                         f"{replay_bytes / 2**20:.0f} MiB per run), more than this process's devices' "
                         f"{have / 2**30:.1f} GiB: lower --seeds, --steps, --replay-size or --batch-size")
