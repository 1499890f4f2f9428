"""Algorithm 1 of the paper as compiled programs (below the driver, `sweep`, which runs them).

A run is N env instances (instance i keeps training context i mod K for the whole run, and
writes to replay partition i mod K) and one agent. One *iteration* steps all N instances once and
then takes N x `updates_per_step` gradient updates, so the paper's budget (30 000 env steps, one
update per env step) is 30 000 / N iterations. Warm-up iterations act at random and do not learn.

Programs (pure, vmapped over the runs of a sweep and sharded over the devices, jitted once each):
- `init(method, train_contexts, key) -> RunState`
- `warmup(state) -> (state, (metrics, identification_loss))`: every warm-up iteration in one
  `lax.scan`, then the two-phase predictive fit of psi and D on the warm-up transitions
  (`identification_steps` gradient steps; traced away for methods that have none);
- `learn_chunk(state, start, n) -> (state, metrics)`: the first `n` of `chunk_iters` learning
  iterations in one loop of dynamic length (the last chunk may be shorter without a second
  program); metrics are `chunk_iters` long, 0 after the `n`th.
The impure driver (`sweep.run_sweep`) owns progress, checkpoints and files; it only ever chunks
the learning loop. `validate` checks a config before anything is written.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import functools
import math
import os
import threading
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from jcpl_jax import agent as agent_lib
from jcpl_jax import buffer as replay
from jcpl_jax import envs, methods, program_cache, timeline, xla_options
from jcpl_jax.buffer import ReplayBuffer, Transition
from jcpl_jax.config import RunConfig
from jcpl_jax.contexts import ContextSet
from jcpl_jax.envs.base import EnvState
from jcpl_jax.methods import Method, is_off
from jcpl_jax.parallel import RunsAxis


# Lay each iteration's updates out in static groups where their actor steps allow it
# (`Trainer._grouped_updates`); False keeps a `lax.cond` per update everywhere, the layout before
# 2026-12-18: the same results to the bit on the CPU, for tests and A/B measurements.
GROUPED_UPDATES = True


def _compile_thread_priority() -> None:
    """A compile thread's start: below the driver's priority where JCPL_COMPILE_NICE asks (Linux
    gives each thread its own nice value; 0, the default, changes nothing)."""
    nice = xla_options.compile_nice()
    if nice and hasattr(os, "setpriority"):
        me = threading.get_native_id()  # never above the priority it started with (that needs privilege)
        os.setpriority(os.PRIO_PROCESS, me, max(nice, os.getpriority(os.PRIO_PROCESS, me)))


_COMPILER = concurrent.futures.ThreadPoolExecutor(max_workers=max(2, min(8, os.cpu_count() or 2)),
                                                  thread_name_prefix="jcpl-compile",
                                                  initializer=_compile_thread_priority)


@struct.dataclass
class RunState:
    """Everything one run needs to continue; a sweep stacks runs on a leading axis."""

    agent: agent_lib.AgentState
    buffer: ReplayBuffer
    env: EnvState  # (N,) env instances
    key: jax.Array
    method: Method
    contexts: jax.Array  # (N,) context value of each env instance


class IterationMetrics(NamedTuple):
    episode_return: jax.Array  # (N,) return of the episode that ended in this iteration, per instance
    episode_length: jax.Array  # (N,) its length
    episode_done: jax.Array  # (N,) bool: an episode ended
    update: agent_lib.UpdateMetrics  # mean over the iteration's updates; zeros while warming up


@dataclasses.dataclass(frozen=True)
class Budget:
    """How a run's env-step budget maps onto iterations, updates and replay slots."""

    num_envs: int  # N
    num_partitions: int  # K = |C_train|
    warmup_iters: int
    learn_iters: int
    updates_per_iter: int  # N x updates_per_step
    capacity: int  # replay slots per partition
    chunk_iters: int  # learning iterations per compiled chunk

    @property
    def iterations(self) -> int:
        return self.warmup_iters + self.learn_iters

    @property
    def env_steps(self) -> int:
        return self.iterations * self.num_envs

    @property
    def updates(self) -> int:
        return self.learn_iters * self.updates_per_iter


def make_budget(config: RunConfig, contexts: ContextSet) -> Budget:
    """The run's budget; raises ValueError naming the bad value."""
    k = len(contexts.train)
    n = config.num_envs or k
    for name in ("seeds", "steps", "updates_per_step", "log_every"):
        if getattr(config, name) <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(config, name)}")
    if config.num_envs < 0 or n % k:
        raise ValueError(f"--num-envs must be a positive multiple of |C_train| = {k} for {config.env}, "
                         f"got {config.num_envs}")
    if config.eval_episodes < 0:
        raise ValueError(f"--eval-episodes must be >= 0, got {config.eval_episodes}")
    sac, enc = config.sac, config.encoder
    if enc.identification_steps < 0:
        raise ValueError(f"--identification-steps must be >= 0, got {enc.identification_steps}")
    for name, value in (("batch_size", sac.batch_size), ("replay_size", sac.replay_size),
                        ("policy_frequency", sac.policy_frequency), ("latent_size", enc.latent_size),
                        ("context_list_size", enc.context_list_size)):
        if value <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {value}")
    if sac.learning_starts < 0:
        raise ValueError(f"--learning-starts must be >= 0, got {sac.learning_starts}")
    if config.steps <= sac.learning_starts:
        raise ValueError(f"--steps ({config.steps}) must exceed the warm-up --learning-starts "
                         f"({sac.learning_starts}): nothing would be learned")
    iterations = math.ceil(config.steps / n)
    warmup = max(1, math.ceil(sac.learning_starts / n))  # at least one: updates need data
    if iterations <= warmup:
        raise ValueError(f"--steps ({config.steps}) leaves no learning iteration after the warm-up "
                         f"with {n} env instances")
    learn = iterations - warmup
    capacity = min(math.ceil(sac.replay_size / k), iterations * (n // k))
    chunk = max(1, min(learn, math.ceil(config.log_every / n)))
    return Budget(n, k, warmup, learn, n * config.updates_per_step, capacity, chunk)


def _shapes(tree) -> tuple:
    return tuple((x.shape, x.dtype) for x in jax.tree.leaves(tree))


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
        self._update = agent_lib.make_update(self.agent)
        # every instance's step, jitted inside the programs: warm-up and learning trace it once
        self._step_envs = jax.jit(self._step_instances)
        self._identify = agent_lib.make_identify(self.agent)
        b = self.budget
        self.partition = jnp.arange(b.num_envs, dtype=jnp.int32) % b.num_partitions  # (N,)
        self.traces = collections.Counter()  # how often each program was traced (tests assert 1)
        self.init = jax.jit(self.runs.map(self._init, (True, True, True)))
        self.warmup = jax.jit(self.runs.map(self._warmup, (True,)), donate_argnums=0)
        self.learn_chunk = jax.jit(self.runs.map(self._learn_chunk, (True, False, False)), donate_argnums=0)
        self._evaluators: dict[tuple, Callable] = {}  # (eval episodes, hold_latent) -> jitted evaluator
        self._compiled: dict[tuple, concurrent.futures.Future] = {}
        self._init_traces: dict[tuple, jax.stages.Traced] = {}
        self._init_infos: dict[tuple, RunState] = {}  # init's result shapes per input shape
        self._lock = threading.Lock()
        # what the programs are made of besides their arguments' shapes (`program_cache`): not the
        # run folder, nor the first seed (the seeds' keys are arguments)
        self._fingerprint = program_cache.fingerprint(dataclasses.replace(config, out="", seed=0), self.static_method,
                                                      [str(d) for d in self.runs.devices])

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
                self._compiled[key] = _COMPILER.submit(self._build, key, jitted, args, one_shot, trace)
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
        self._step_envs.trace(one.env, jax.ShapeDtypeStruct((n, self.env.action_size), jnp.float32),
                              one.contexts, jax.ShapeDtypeStruct((n,) + one.key.shape, one.key.dtype))

    def _evaluator_future(self, episodes: int, rows: int, state: RunState | None = None, hold_latent: bool = False):
        from jcpl_jax import evaluation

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
        contexts = jax.ShapeDtypeStruct((len(self.contexts.eval),), jnp.float32)
        held = jax.ShapeDtypeStruct((rows, len(self.contexts.eval), self.agent.encoder_cfg.latent_size), jnp.float32)
        sharded = self.runs.abstract((params, method, jax.ShapeDtypeStruct((rows, 2), jnp.uint32),
                                      jax.ShapeDtypeStruct((rows,), jnp.bool_)) + ((held,) if hold_latent else ()))
        return self._compile(key, self._evaluators[episodes, hold_latent],
                             sharded[0], sharded[1], contexts, *sharded[2:], one_shot=True)

    def _example_inputs(self, rows: int):
        method = methods.make_method("hidden", self.contexts)
        return (methods.stack([method] * rows), jnp.zeros((rows, self.budget.num_partitions), jnp.float32),
                jnp.zeros((rows, 2), jnp.uint32))

    def compiled_evaluator(self, episodes: int, rows: int, hold_latent: bool = False):
        """The compiled evaluator for `rows` runs (compiling it now, unless it was started before);
        `hold_latent`: the one that acts on given latents (`evaluation.make_evaluator`)."""
        return self._evaluator_future(episodes, rows, hold_latent=hold_latent).result()

    # ---- pure pieces ----------------------------------------------------------------------------

    def _init(self, method: Method, train_contexts: jax.Array, key: jax.Array) -> RunState:
        k_agent, k_env, k_run = jax.random.split(key, 3)
        contexts = train_contexts[self.partition]
        env_state = jax.vmap(lambda k, c: envs.reset_for_step(self.env, k, c))(
            jax.random.split(k_env, self.budget.num_envs), contexts)
        o = jnp.zeros((self.env.observation_size,), jnp.float32)
        example = Transition(obs=o, action=jnp.zeros((self.env.action_size,), jnp.float32),
                             reward=jnp.float32(0), next_obs=o, terminated=jnp.bool_(False),
                             context=jnp.float32(0))
        return RunState(
            agent=agent_lib.init(self.agent, k_agent, method),
            buffer=replay.init(example, self.budget.num_partitions, self.budget.capacity),
            env=env_state, key=k_run, method=method, contexts=contexts)

    def _env_step(self, state: RunState, action: jax.Array, key: jax.Array):
        """Steps all instances, stores their transitions; returns (state, episode part of metrics)."""
        keys = jax.random.split(key, self.budget.num_envs)
        env_state, reached = self._step_envs(state.env, action, state.contexts, keys)
        transition = Transition(obs=state.env.obs, action=action, reward=reached.reward,
                                next_obs=reached.obs, terminated=reached.terminated, context=state.contexts)
        buffer = replay.add(state.buffer, transition, self.partition)
        done = reached.done
        return state.replace(env=env_state, buffer=buffer), (reached.episode_return, reached.time, done)

    def _step_instances(self, env: EnvState, action: jax.Array, contexts: jax.Array, keys: jax.Array):
        """(N,) instances' `step_auto_reset` -> (state to act on, state reached)."""
        self.traces["env_step"] += 1
        return jax.vmap(functools.partial(envs.step_auto_reset, self.env))(env, action, contexts, keys)

    def _method(self, state: RunState) -> Method:
        return state.method if self.static_method is None else self.static_method

    def _zero_update_metrics(self) -> agent_lib.UpdateMetrics:
        return agent_lib.UpdateMetrics(*([jnp.zeros((), jnp.float32)] * len(agent_lib.UpdateMetrics._fields)))

    def _warmup_iteration(self, state: RunState, _) -> tuple[RunState, IterationMetrics]:
        key, k_action, k_env = jax.random.split(state.key, 3)
        action = jax.random.uniform(k_action, (self.budget.num_envs, self.env.action_size),
                                    minval=-1.0, maxval=1.0)
        state, episodes = self._env_step(state.replace(key=key), action, k_env)
        return state, IterationMetrics(*episodes, self._zero_update_metrics())

    def _warmup(self, state: RunState) -> tuple[RunState, tuple[IterationMetrics, jax.Array]]:
        self.traces["warmup"] += 1
        state, metrics = jax.lax.scan(self._warmup_iteration, state, None, length=self.budget.warmup_iters)
        state, identification_loss = self._identification(state)
        return state, (metrics, identification_loss)

    def _identification(self, state: RunState) -> tuple[RunState, jax.Array]:
        """Two-phase predictive identification (the paper's section 3.1): psi and D fitted on the
        warm-up transitions, batches as in learning; -> (state, (identification_steps,) losses).

        The key is split whatever the method, so a traced sweep and a specialised program give a
        run the same random streams.
        """
        steps = self.config.encoder.identification_steps
        key, k_fit = jax.random.split(state.key)
        state = state.replace(key=key)
        method = self._method(state)
        if steps == 0 or is_off(method.identify_first):
            return state, jnp.zeros((steps,), jnp.float32)
        h, b = self.config.encoder.context_list_size, self.config.sac.batch_size

        def one(agent_state, key):
            k_batch, k_lists = jax.random.split(key)
            batch, partition = replay.sample(state.buffer, k_batch, b)
            lists, valid = replay.sample_context(state.buffer, k_lists, partition, h)
            return self._identify(agent_state, batch, lists, valid, method)

        agent_state, loss = jax.lax.scan(one, state.agent, jax.random.split(k_fit, steps))
        return state.replace(agent=agent_state), loss * method.identify_first

    def _learn_iteration(self, state: RunState, iteration: jax.Array) -> tuple[RunState, IterationMetrics]:
        """Algorithm 1, one env step of every instance and its gradient updates.

        `iteration` (unbatched int32) counts learning iterations from 0; it fixes which updates
        take actor steps, identically for every run.
        """
        self.traces["learn_iteration"] += 1
        h = self.config.encoder.context_list_size
        key, k_lists, k_action, k_env, k_updates = jax.random.split(state.key, 5)
        # act on s + l, l from h transitions of each instance's own context (0 if none stored)
        method = self._method(state)
        lists, valid = replay.sample_context(state.buffer, k_lists, self.partition, h)
        action = self.agent.act(state.agent.params, state.env.obs, state.contexts, lists, valid,
                                method, k_action)
        state, episodes = self._env_step(state.replace(key=key), action, k_env)

        u = self.budget.updates_per_iter
        freq = self.config.sac.policy_frequency
        b = self.config.sac.batch_size
        # Every batch and context list of this iteration's u updates in one draw: the replay does not
        # change between them, so u x B transitions uniform over the buffer are u batches of B, and
        # the gathers run once per iteration instead of once per update.
        k_batch, k_blists, k_update = jax.random.split(k_updates, 3)
        batches, partition = replay.sample(state.buffer, k_batch, u * b)
        blists, bvalid = replay.sample_context(state.buffer, k_blists, partition, h)
        per_update = lambda x: x.reshape((u, b) + x.shape[1:])
        data = jax.tree.map(per_update, (batches, blists, bvalid))

        keys = jax.random.split(k_update, u)
        if GROUPED_UPDATES and u % freq == 0:  # every iteration's actor steps at the same places
            agent_state, rows = self._grouped_updates(state.agent, (keys, data), method)
        else:
            def one_update(agent_state, xs):
                j, key, (batch, lists, valid) = xs
                actor_step = (iteration * u + j) % freq == freq - 1
                agent_state, m = self._update(agent_state, batch, lists, valid, method, key, actor_step)
                # the update's 8 scalars as one row, one scan output instead of 8: per iteration 6 copies
                # and 5 fusions fewer in the CPU's HLO (experiments/hlo_ops.py)
                return agent_state, jnp.stack(m)

            agent_state, rows = jax.lax.scan(one_update, state.agent, (jnp.arange(u), keys, data))
        m = agent_lib.UpdateMetrics(*rows.T)  # fields (u,)
        actor_steps = jnp.sum(m.actor_steps)
        per_actor_step = jnp.maximum(jnp.sum(m.actor_steps > 0), 1)
        update = agent_lib.UpdateMetrics(
            critic_loss=jnp.mean(m.critic_loss), q=jnp.mean(m.q), predictor_loss=jnp.mean(m.predictor_loss),
            actor_loss=jnp.sum(m.actor_loss) / per_actor_step, alpha_loss=jnp.sum(m.alpha_loss) / per_actor_step,
            alpha=m.alpha[-1], entropy=jnp.sum(m.entropy) / per_actor_step, actor_steps=actor_steps)
        return state.replace(agent=agent_state), IterationMetrics(*episodes, update)

    def _grouped_updates(self, agent_state, xs, method: Method):
        """An iteration's u updates when u is a multiple of freq (MountainCar's and Ant's 6 per
        iteration with freq 2): a scan over u / freq groups of freq updates, unrolled, the last of each
        taking the actor steps, as CleanRL's `global_step % policy_frequency == 0` (counted from 0)
        has it. Known when tracing, so no update branches at run time: a `lax.cond` per update costs
        a GPU the predicate's trip to the host and a copy of every actor leaf it passes through (the
        learning loop's H100 HLO, MountainCar, S = 10: 63 copies and ~169 kernels per update with
        it, 4 and ~89 without; experiments/hlo_ops.py --gpu h100). Where u is not a multiple of freq
        (CartPole's and Pendulum's 5) the pattern changes from iteration to iteration and the
        updates keep their `lax.cond`: a `lax.switch` over the patterns compiled 2.5x longer.
        `xs`: (keys, (batches, lists, valid)), each (u, ...) -> (state, (u, 8) metric rows)."""
        u, freq = self.budget.updates_per_iter, self.config.sac.policy_frequency

        def group(agent_state, xs):
            rows = []
            for k in range(freq):
                key, (batch, lists, valid) = jax.tree.map(lambda x: x[k], xs)
                agent_state, m = self._update(agent_state, batch, lists, valid, method, key, k == freq - 1)
                rows.append(jnp.stack(m))  # the update's 8 scalars as one row: one output instead of 8
            return agent_state, jnp.stack(rows)

        groups = jax.tree.map(lambda x: x.reshape((u // freq, freq) + x.shape[1:]), xs)
        agent_state, rows = jax.lax.scan(group, agent_state, groups)
        return agent_state, rows.reshape((u,) + rows.shape[2:])

    def _learn_chunk(self, state: RunState, start: jax.Array, n: jax.Array):
        """The first `n` of `chunk_iters` iterations as one loop of dynamic length; the metrics of
        the iterations not run stay 0. (Not a scan with a `lax.cond` around each iteration: on an
        H100 that cost hidden 9% and jcpl 8% of their updates/s at 10 runs, for ~1.4 kernels per
        update; most likely the predicate's trip to the host that a GPU conditional waits for.)"""
        self.traces["learn_chunk"] += 1
        # an iteration's metrics are the warm-up's fields: (N,) episode return, length and end as in
        # the env state, and the update's scalars (built, not traced for: tracing an iteration for
        # its shapes made tracing this program take Ant 7.3-8.4 s of host time instead of 4.8-5.2 s
        # on the 2-core CPU; the lowered program is the same)
        env = state.env
        one = IterationMetrics(jnp.zeros_like(env.episode_return), jnp.zeros_like(env.time),
                               jnp.zeros_like(env.terminated), self._zero_update_metrics())
        metrics = jax.tree.map(lambda x: jnp.zeros((self.budget.chunk_iters,) + x.shape, x.dtype), one)

        def body(i, carry):
            state, metrics = carry
            state, m = self._learn_iteration(state, start + i)
            return state, jax.tree.map(lambda all_, x: all_.at[i].set(x), metrics, m)

        return jax.lax.fori_loop(0, jnp.minimum(n, self.budget.chunk_iters), body, (state, metrics))


# ---- checks of a config before anything runs --------------------------------------------------

MAX_ITERATIONS = 2**31 - 1  # iteration indices are int32 inside the programs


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
