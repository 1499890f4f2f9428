"""Algorithm 1 of the paper as pure functions of one run's state (`Loop`); the running wing's
`programs.Trainer` vmaps them over the runs of a sweep, shards them over devices and compiles them.

A run is N env instances (instance i keeps training context i mod K for the whole run, and
writes to replay partition i mod K) and one agent. One *iteration* steps all N instances once and
then takes N x `updates_per_step` gradient updates, so the paper's budget (30 000 env steps, one
update per env step) is 30 000 / N iterations. Warm-up iterations act at random and do not learn.

- `init(method, train_contexts, key) -> RunState`
- `warmup(state) -> (state, (metrics, identification_loss))`: every warm-up iteration in one
  `lax.scan`, then psi's input scaling where `--encoder-norm warmup`, then the two-phase
  predictive fit of psi and D on the warm-up transitions (`identification_steps` gradient steps;
  traced away for methods that have none);
- `learn_chunk(state, start, n) -> (state, metrics)`: the first `n` of `chunk_iters` learning
  iterations in one loop of dynamic length (the last chunk may be shorter without a second
  program); metrics are `chunk_iters` long, 0 after the `n`th.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from jcpl_jax import envs
from jcpl_jax.config import RunConfig
from jcpl_jax.contexts import ContextSet
from jcpl_jax.envs.base import EnvState
from jcpl_jax.algorithm import agent as agent_lib
from jcpl_jax.algorithm import buffer as replay
from jcpl_jax.algorithm import methods
from jcpl_jax.algorithm.buffer import ReplayBuffer, Transition
from jcpl_jax.algorithm.methods import is_off, Method

# Lay each iteration's updates out in static groups where their actor steps allow it
# (`Loop._grouped_updates`); False keeps a `lax.cond` per update everywhere: the same results to
# the bit on the CPU, for tests and A/B measurements.
GROUPED_UPDATES = True


@struct.dataclass
class RunState:
    """Everything one run needs to continue; a sweep stacks runs on a leading axis."""

    agent: agent_lib.AgentState
    buffer: ReplayBuffer
    env: EnvState  # (N,) env instances
    key: jax.Array
    method: Method
    contexts: jax.Array  # (N,) or (N, d) context of each env instance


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


class Loop:
    """Algorithm 1 for one run of `config` on `env` with `agent`: pure, jittable functions of a
    `RunState` (the driver vmaps them over a sweep's runs).

    `static_method`: the one method every run will use, specialised into the functions (what it
    never uses is not computed); None keeps the method traced data of the state.
    """

    def __init__(self, config: RunConfig, env, agent: agent_lib.AgentDef, budget: Budget,
                 static_method: Method | None = None):
        self.config, self.env, self.agent, self.budget = config, env, agent, budget
        self.static_method = None if static_method is None else methods.specialise(static_method)
        self._update = agent_lib.make_update(agent)
        self._identify = agent_lib.make_identify(agent)
        # every instance's step, jitted inside the programs: warm-up and learning trace it once
        self.step_envs = jax.jit(self.step_instances)
        self.partition = jnp.arange(budget.num_envs, dtype=jnp.int32) % budget.num_partitions  # (N,)
        self.traces = collections.Counter()  # how often each function was traced (tests assert 1)

    def init(self, method: Method, train_contexts: jax.Array, key: jax.Array) -> RunState:
        k_agent, k_env, k_run = jax.random.split(key, 3)
        contexts = train_contexts[self.partition]
        env_state = jax.vmap(lambda k, c: envs.reset_for_step(self.env, k, c))(
            jax.random.split(k_env, self.budget.num_envs), contexts)
        o = jnp.zeros((self.env.observation_size,), jnp.float32)
        example = Transition(obs=o, action=jnp.zeros((self.env.action_size,), jnp.float32),
                             reward=jnp.float32(0), next_obs=o, terminated=jnp.bool_(False),
                             context=jnp.zeros(self.env.contexts.shape, jnp.float32))
        return RunState(
            agent=agent_lib.init(self.agent, k_agent, method),
            buffer=replay.init(example, self.budget.num_partitions, self.budget.capacity),
            env=env_state, key=k_run, method=method, contexts=contexts)

    def _env_step(self, state: RunState, action: jax.Array, key: jax.Array):
        """Steps all instances, stores their transitions; returns (state, episode part of metrics)."""
        keys = jax.random.split(key, self.budget.num_envs)
        env_state, reached = self.step_envs(state.env, action, state.contexts, keys)
        transition = Transition(obs=state.env.obs, action=action, reward=reached.reward,
                                next_obs=reached.obs, terminated=reached.terminated, context=state.contexts)
        buffer = replay.add(state.buffer, transition, self.partition)
        done = reached.done
        return state.replace(env=env_state, buffer=buffer), (reached.episode_return, reached.time, done)

    def step_instances(self, env: EnvState, action: jax.Array, contexts: jax.Array, keys: jax.Array):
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

    def warmup(self, state: RunState) -> tuple[RunState, tuple[IterationMetrics, jax.Array]]:
        self.traces["warmup"] += 1
        state, metrics = jax.lax.scan(self._warmup_iteration, state, None, length=self.budget.warmup_iters)
        state = self._fit_encoder_norm(state)
        state, identification_loss = self._identification(state)
        return state, (metrics, identification_loss)

    def _fit_encoder_norm(self, state: RunState) -> RunState:
        """`--encoder-norm warmup`: psi's input standardised by the statistics of every warm-up
        transition (before the two-phase fit, which then sees the scaled input)."""
        if not self.agent.encoder.normalise:
            return state
        b, buffer, params = self.budget, state.buffer, state.agent.params
        # every partition's filled slots, known when tracing: N / K per warm-up iteration, up to capacity
        filled = min(b.capacity, b.warmup_iters * (b.num_envs // b.num_partitions))
        rows = buffer.rows[:, :filled].reshape(-1, buffer.rows.shape[-1])  # (K x filled, width)
        encoder = self.agent.fit_encoder_norm(params.encoder, replay.unpack(buffer.layout, rows))
        return state.replace(agent=state.agent.replace(params=params.replace(encoder=encoder)))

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

    def learn_iteration(self, state: RunState, iteration: jax.Array) -> tuple[RunState, IterationMetrics]:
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

    def learn_chunk(self, state: RunState, start: jax.Array, n: jax.Array):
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
            state, m = self.learn_iteration(state, start + i)
            return state, jax.tree.map(lambda all_, x: all_.at[i].set(x), metrics, m)

        return jax.lax.fori_loop(0, jnp.minimum(n, self.budget.chunk_iters), body, (state, metrics))
