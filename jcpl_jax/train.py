"""Algorithm 1 of the paper as compiled programs, the impure driver around them, and the CLI.

    python -m jcpl_jax.train --env pendulum --method jcpl --seeds 10

A run is N env instances (instance i keeps training context i mod K for the whole run, and
writes to replay partition i mod K) and one agent. One *iteration* steps all N instances once and
then takes N x `updates_per_step` gradient updates, so the paper's budget (30 000 env steps, one
update per env step) is 30 000 / N iterations. Warm-up iterations act at random and do not learn.

Programs (pure, vmapped over the runs of a sweep, jitted once each):
- `init(method, train_contexts, key) -> RunState`
- `warmup(state) -> (state, metrics)`: every warm-up iteration in one `lax.scan`;
- `learn_chunk(state, start, n) -> (state, metrics)`: `chunk_iters` learning iterations in one
  `lax.scan`, of which the first `n` run (the last chunk may be shorter; the rest are skipped by a
  `lax.cond` on the unbatched iteration index, so no second program is compiled).
The driver (`run_sweep`) owns progress, timing and files; it only ever chunks the scan.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import os
import sys
import time
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jcpl_jax import agent as agent_lib
from jcpl_jax import buffer as replay
from jcpl_jax import envs, methods, results
from jcpl_jax.buffer import ReplayBuffer, Transition
from jcpl_jax.checkpoint import Checkpointer
from jcpl_jax.config import OneLineParser, RunConfig, add_arguments, from_arguments
from jcpl_jax.contexts import ContextSet
from jcpl_jax.envs.base import EnvState
from jcpl_jax.methods import Method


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


class Trainer:
    """The compiled programs of one env and configuration; runs (methods, seeds) are data.

    `static_method`: the one method every run of the sweeps will use, specialised into the
    program (what it never uses is not computed); None keeps the method traced, so one program
    serves sweeps that mix methods.
    """

    def __init__(self, config: RunConfig, static_method: Method | None = None):
        self.config = config
        self.static_method = None if static_method is None else methods.specialise(static_method)
        self.env = envs.make(config.env)
        self.contexts = self.env.contexts
        self.budget = make_budget(config, self.contexts)
        self.agent = agent_lib.AgentDef(self.env.observation_size, self.env.action_size,
                                        config.sac, config.encoder)
        self._update = agent_lib.make_update(self.agent)
        b = self.budget
        self.partition = jnp.arange(b.num_envs, dtype=jnp.int32) % b.num_partitions  # (N,)
        self.traces = collections.Counter()  # how often each program was traced (tests assert 1)
        self.init = jax.jit(jax.vmap(self._init))
        self.warmup = jax.jit(jax.vmap(self._warmup), donate_argnums=0)
        self.learn_chunk = jax.jit(jax.vmap(self._learn_chunk, in_axes=(0, None, None)), donate_argnums=0)

    # ---- pure pieces ----------------------------------------------------------------------------

    def _init(self, method: Method, train_contexts: jax.Array, key: jax.Array) -> RunState:
        k_agent, k_env, k_run = jax.random.split(key, 3)
        contexts = train_contexts[self.partition]
        env_state = jax.vmap(self.env.reset)(jax.random.split(k_env, self.budget.num_envs), contexts)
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
        env_state, reached = jax.vmap(lambda s, a, c, k: envs.step_auto_reset(self.env, s, a, c, k))(
            state.env, action, state.contexts, keys)
        transition = Transition(obs=state.env.obs, action=action, reward=reached.reward,
                                next_obs=reached.obs, terminated=reached.terminated, context=state.contexts)
        buffer = replay.add(state.buffer, transition, self.partition)
        done = reached.done
        return state.replace(env=env_state, buffer=buffer), (reached.episode_return, reached.time, done)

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

    def _warmup(self, state: RunState) -> tuple[RunState, IterationMetrics]:
        self.traces["warmup"] += 1
        return jax.lax.scan(self._warmup_iteration, state, None, length=self.budget.warmup_iters)

    def _learn_iteration(self, state: RunState, iteration: jax.Array) -> tuple[RunState, IterationMetrics]:
        """Algorithm 1, one env step of every instance and its gradient updates.

        `iteration` (unbatched int32) counts learning iterations from 0; it fixes which updates
        take actor steps, identically for every run.
        """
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

        def one_update(agent_state, xs):
            j, key = xs
            k_batch, k_lists, k_update = jax.random.split(key, 3)
            batch, partition = replay.sample(state.buffer, k_batch, self.config.sac.batch_size)
            lists, valid = replay.sample_context(state.buffer, k_lists, partition, h)
            actor_step = (iteration * u + j) % freq == freq - 1
            return self._update(agent_state, batch, lists, valid, method, k_update, actor_step)

        agent_state, m = jax.lax.scan(one_update, state.agent,
                                      (jnp.arange(u), jax.random.split(k_updates, u)))
        actor_steps = jnp.sum(m.actor_steps)
        per_actor_step = jnp.maximum(jnp.sum(m.actor_steps > 0), 1)
        update = agent_lib.UpdateMetrics(
            critic_loss=jnp.mean(m.critic_loss), q=jnp.mean(m.q), predictor_loss=jnp.mean(m.predictor_loss),
            actor_loss=jnp.sum(m.actor_loss) / per_actor_step, alpha_loss=jnp.sum(m.alpha_loss) / per_actor_step,
            alpha=m.alpha[-1], entropy=jnp.sum(m.entropy) / per_actor_step, actor_steps=actor_steps)
        return state.replace(agent=agent_state), IterationMetrics(*episodes, update)

    def _learn_chunk(self, state: RunState, start: jax.Array, n: jax.Array):
        self.traces["learn_chunk"] += 1
        metrics_shape = jax.eval_shape(lambda s: self._learn_iteration(s, start)[1], state)

        def body(state, i):
            def skip(state):
                return state, jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), metrics_shape)
            return jax.lax.cond(i < n, lambda s: self._learn_iteration(s, start + i), skip, state)

        return jax.lax.scan(body, state, jnp.arange(self.budget.chunk_iters))


# ---- the impure driver --------------------------------------------------------------------------

@dataclasses.dataclass
class Sweep:
    """What the CLI and the experiments hand to `run_sweep`: one row per run."""

    labels: list[str]  # method label of each run
    seeds: list[int]
    methods: Method  # stacked, leading axis = runs
    train_contexts: np.ndarray  # (runs, K)


def make_sweep(config: RunConfig, labels: Sequence[str], seeds: Sequence[int]) -> Sweep:
    """Runs for every (method label, seed) pair, labels outermost (see `methods.parse_label`)."""
    contexts = envs.make(config.env).contexts
    names, run_seeds, specs, ctx = [], [], [], []
    for label in labels:
        name, options = methods.parse_label(
            label, encoder_grad=config.encoder_grad, predictive_variant=config.predictive_variant,
            explicit_context=config.explicit_context)
        spec = methods.make_method(name, contexts, **options)
        for seed in seeds:
            names.append(label)
            run_seeds.append(int(seed))
            specs.append(spec)
            ctx.append(methods.train_contexts(name, contexts))
    return Sweep(names, run_seeds, methods.stack(specs), np.stack(ctx))


class Progress:
    """One status line per chunk on stderr: steps, throughput, latest return and losses."""

    def __init__(self, label: str, total_steps: int, runs: int, enabled: bool = True):
        self.label, self.total, self.runs, self.enabled = label, total_steps, runs, enabled
        self.start = self.last_time = time.perf_counter()
        self.last_steps = 0
        self.tty = sys.stderr.isatty()

    def show(self, steps: int, ret: float, critic_loss: float, final: bool = False) -> None:
        """`steps` per run so far; the rate is that of the steps since the previous line."""
        if not self.enabled:
            return
        now = time.perf_counter()
        elapsed = now - self.start
        rate = (steps - self.last_steps) * self.runs / max(now - self.last_time, 1e-9)
        self.last_time, self.last_steps = now, steps
        line = (f"[{self.label}] {steps:>7d}/{self.total} env steps {100 * steps / self.total:5.1f}% "
                f"| {rate:8.0f} steps/s (sweep) | return {ret:9.2f} | critic loss {critic_loss:8.3f} "
                f"| {elapsed:6.1f} s")
        end = "\n" if (final or not self.tty) else ""
        print(("\r" if self.tty else "") + line, end=end, file=sys.stderr, flush=True)


def _tree_host(tree):
    return jax.tree.map(np.asarray, tree)


def _concat(chunks: list):
    return jax.tree.map(lambda *xs: np.concatenate(xs, axis=1), *chunks)


def _recent_return(metrics: IterationMetrics, last: int = 50) -> float:
    done = metrics.episode_done[:, -last:]
    ret = metrics.episode_return[:, -last:]
    return float(np.sum(ret * done) / max(np.sum(done), 1)) if np.any(done) else float("nan")


@dataclasses.dataclass
class SweepResult:
    state: RunState  # final state of every run (on device)
    metrics: IterationMetrics  # host arrays, [runs, iterations, ...]
    budget: Budget
    timings: dict  # seconds: compile_warmup, warmup, compile_learn, learn


def run_sweep(trainer: Trainer, sweep: Sweep, progress: bool = True,
              checkpointer: Checkpointer | None = None) -> SweepResult:
    """Trains every run of `sweep` to the end of its budget (the impure driver).

    With a `checkpointer`, the final state is saved (step = learning iterations done).
    """
    b = trainer.budget
    keys = jnp.stack([jax.random.PRNGKey(s) for s in sweep.seeds])
    label = f"{trainer.config.env} {'+'.join(dict.fromkeys(sweep.labels))}"
    bar = Progress(label, b.env_steps, len(sweep.seeds), progress)
    timings = {}
    t0 = time.perf_counter()
    state = trainer.init(sweep.methods, jnp.asarray(sweep.train_contexts), keys)
    warm = trainer.warmup.lower(state).compile()
    timings["compile_warmup"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    state, m = warm(state)
    chunks = [_tree_host(m)]
    timings["warmup"] = time.perf_counter() - t0
    bar.show(b.warmup_iters * b.num_envs, _recent_return(chunks[-1]), 0.0)

    t0 = time.perf_counter()
    learn = trainer.learn_chunk.lower(state, jnp.int32(0), jnp.int32(0)).compile()
    timings["compile_learn"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    for start in range(0, b.learn_iters, b.chunk_iters):
        n = min(b.chunk_iters, b.learn_iters - start)
        state, m = learn(state, jnp.int32(start), jnp.int32(n))
        m = jax.tree.map(lambda x: x[:, :n], _tree_host(m))
        chunks.append(m)
        steps = (b.warmup_iters + start + n) * b.num_envs
        bar.show(steps, _recent_return(m), float(np.mean(m.update.critic_loss)), final=steps == b.env_steps)
    timings["learn"] = time.perf_counter() - t0
    metrics = _concat(chunks)
    if checkpointer is not None:
        t0 = time.perf_counter()
        checkpointer.save(b.learn_iters, state, metrics, _meta(sweep, b.learn_iters))
        timings["checkpoint"] = time.perf_counter() - t0
    return SweepResult(state, metrics, b, timings)


def _meta(sweep: Sweep, learn_iters_done: int) -> dict:
    return {"learn_iters_done": learn_iters_done, "labels": sweep.labels, "seeds": sweep.seeds}


def _specialised(sweep: Sweep) -> Method | None:
    """The sweep's one method, if all its runs share one label (else None: keep it traced)."""
    if len(set(sweep.labels)) != 1:
        return None
    return jax.tree.map(lambda x: x[0], sweep.methods)


def abstract_metrics(trainer: Trainer, runs: int) -> IterationMetrics:
    """Shapes of a sweep's full per-iteration metrics (to restore them from a checkpoint)."""
    b = trainer.budget
    it = b.iterations
    f32 = lambda *shape: jax.ShapeDtypeStruct((runs, it) + shape, jnp.float32)
    update = agent_lib.UpdateMetrics(*([f32()] * len(agent_lib.UpdateMetrics._fields)))
    return IterationMetrics(f32(b.num_envs), jax.ShapeDtypeStruct((runs, it, b.num_envs), jnp.int32),
                            jax.ShapeDtypeStruct((runs, it, b.num_envs), jnp.bool_), update)


def load_run(run_dir: str) -> tuple[Trainer, Sweep, RunState]:
    """Rebuilds the trainer and sweep of a run folder and restores its latest checkpoint."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{run_dir} is not a run folder (no config.json)")
    try:
        saved = results.read_json(path)
        config = RunConfig.from_dict(saved["config"])
        labels, seeds = saved["labels"], saved["seeds"]
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path} is corrupt: {err}") from None
    sweep = make_sweep(config, sorted(set(labels), key=labels.index), sorted(set(seeds), key=seeds.index))
    if sweep.labels != labels or sweep.seeds != seeds:
        raise ValueError(f"{path}: runs are not a (label x seed) grid")
    trainer = Trainer(config, static_method=_specialised(sweep))
    ckpt_dir = os.path.join(run_dir, "checkpoint")
    checkpointer = Checkpointer(ckpt_dir) if os.path.isdir(ckpt_dir) else None
    step = None if checkpointer is None else checkpointer.latest_step()
    if step is None:
        raise FileNotFoundError(f"{run_dir} has no checkpoint to evaluate (train it first)")
    abstract = jax.eval_shape(trainer.init, sweep.methods, jnp.asarray(sweep.train_contexts),
                              jnp.stack([jax.random.PRNGKey(s) for s in sweep.seeds]))
    try:
        state, _, _ = checkpointer.restore(step, abstract, abstract_metrics(trainer, len(seeds)))
    except Exception as err:  # orbax raises several types for a damaged checkpoint
        raise ValueError(f"checkpoint {step} in {ckpt_dir} cannot be restored: {err}") from None
    return trainer, sweep, state


# ---- the command line ---------------------------------------------------------------------------

def parse_args(argv: Sequence[str] | None = None) -> RunConfig:
    parser = OneLineParser(
        prog="python -m jcpl_jax.train",
        description="Train SAC with one of the paper's context methods on a contextual env; "
                    "every default reproduces the paper.")
    add_arguments(parser, RunConfig)
    ns = parser.parse_args(argv)
    config = from_arguments(RunConfig, ns)
    try:
        validate(config)
    except ValueError as err:
        parser.error(str(err))
    return config


def validate(config: RunConfig) -> None:
    """Checks everything the run will need before anything is written."""
    if config.env not in envs.REGISTRY:
        raise ValueError(f"unknown environment {config.env!r}; valid names: {', '.join(envs.REGISTRY)}")
    contexts = envs.make(config.env).contexts
    name, options = methods.parse_label(config.method, encoder_grad=config.encoder_grad,
                                        predictive_variant=config.predictive_variant,
                                        explicit_context=config.explicit_context)
    methods.make_method(name, contexts, **options)
    make_budget(config, contexts)


def default_out(config: RunConfig) -> str:
    return config.out or os.path.join("runs", f"{config.env}-{config.method}-seed{config.seed}")


def main(argv: Sequence[str] | None = None) -> int:
    config = parse_args(argv)
    out = default_out(config)
    sweep = make_sweep(config, [config.method], range(config.seed, config.seed + config.seeds))
    trainer = Trainer(config, static_method=_specialised(sweep))
    results.prepare_run_dir(out, config, sweep.labels, sweep.seeds)
    result = run_sweep(trainer, sweep, checkpointer=Checkpointer(os.path.join(out, "checkpoint")))
    summary = results.write_training(out, config, sweep, result)
    if config.eval_episodes:
        from jcpl_jax import evaluate

        evaluation = evaluate.evaluate_sweep(trainer, result.state, sweep.seeds, config.eval_episodes)
        evaluate.write_scores(out, config.env, evaluation, sweep.labels, sweep.seeds, config.eval_episodes,
                              config.steps)
        summary = results.add_evaluation(out, evaluation)
    results.set_status(out, "finished")
    final = summary["final_return_mean"]
    final = "n/a (no episode ended in the last 10% of training)" if final is None else f"{final:.2f}"
    print(f"final return {final} (mean over {config.seeds} seed(s)); results in {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
