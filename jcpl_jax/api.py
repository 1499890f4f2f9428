"""The Python API, what the command lines and the notebooks call:

    import jcpl_jax
    config = jcpl_jax.RunConfig(env="pendulum", steps=10_000)
    result = jcpl_jax.train_sweep(config, methods=["hidden", "jcpl"], seeds=[0, 1], out="runs/demo")
    policy = jcpl_jax.load_policy("runs/demo", method="jcpl", seed=0)
    episode = policy.episode(jcpl_jax.envs.make("pendulum"), 0.5, jax.random.PRNGKey(0))

- `train_sweep` trains every (method, seed) of one env as one compiled program; with `out` it
  writes a run folder (config, curves, summary, scores, checkpoints, status) that `--resume`,
  `load_policy` and `evaluate_sweep` read back.
- `load_policy` returns one trained run as a `Policy`: `act` (one action, from a context list or a
  latent) and `episode` (Algorithm 2 at any context), both jittable and vmappable.
- `evaluate_sweep` evaluates a trained sweep (a result or a run folder) zero-shot on C_eval.
- `reproduce_grid` runs the paper's grid (`grid`) into a results folder and returns each env's summary.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jcpl_jax import faults, files
from jcpl_jax.config import RunConfig
from jcpl_jax.algorithm import evaluation, methods
from jcpl_jax.algorithm.agent import AgentDef, AgentParams
from jcpl_jax.algorithm.buffer import Transition
from jcpl_jax.algorithm.methods import Method
from jcpl_jax.running import sweep as sweep_lib
from jcpl_jax.running import driver, evaluate_runs, folder_lock, guard, parallel, restore, run_folder
from jcpl_jax.running.programs import Trainer, validate
from jcpl_jax.running.sweep import SweepResult


def make_trainer(config: RunConfig, methods_: Sequence[str], seeds: Sequence[int]) -> tuple[Trainer, sweep_lib.Sweep]:
    """The compiled programs and the runs of a sweep: specialised to its method when it has one."""
    method = sweep_lib.specialised(sweep_lib.make_sweep(config, list(methods_), list(seeds)[:1]))
    trainer = Trainer(config, static_method=method if len(set(methods_)) == 1 else None)
    return trainer, sweep_lib.for_trainer(config, list(methods_), list(seeds), trainer)


class RunFolderExists(ValueError):
    """`train_sweep` was pointed at a folder that holds a run, and asked neither to resume it nor to
    overwrite it."""


def train_sweep(config: RunConfig, methods: Sequence[str] | None = None, seeds: Sequence[int] | None = None, *,
                out: str | None = None, checkpoint_every: int = 0, resume: bool = False, overwrite: bool = False,
                progress: bool = True, stop_on_divergence: bool = False, nonfinite_mode: str = "stop",
                logger=None) -> SweepResult:
    """Trains `methods` (labels; default: the config's) x `seeds` (default: the config's) and, if
    `config.eval_episodes`, evaluates them zero-shot (`result.evaluation`).

    out: a run folder to write (and, with `resume`, to continue from its latest checkpoint; a
    folder without a complete checkpoint starts afresh from its saved config). None keeps
    everything in memory. A folder that holds a run is never written over: without `resume` it
    raises RunFolderExists, or with `overwrite` the old run is moved aside first (to
    `<out>.replaced-<time>`). The folder is locked for the whole call (`folder_lock`: one writer).
    logger: a sink of per-chunk scalars (`tensorboard.SweepLogger`), or a function that makes one, called once the run folder is ready (so a failed resume writes
    nothing); train_sweep closes it. nonfinite_mode: `stop` at a NaN/Inf, or `record` the run and
    train on (`nonfinite`; `result.nonfinite_at`). Raises ValueError for a bad config,
    `guard.Interrupted`, `sweep.NonFiniteError` or `sweep.DivergedError` when training stops early
    (the run folder then says so and keeps its last good checkpoint).
    """
    labels = list(methods or [config.method])
    seeds = list(range(config.seed, config.seed + config.seeds) if seeds is None else seeds)
    config = dataclasses.replace(config, seeds=len(seeds))
    validate(config)
    if out is not None:
        faults.point("run-folder")
        if not resume:
            with folder_lock.held(out):  # FolderBusy while another process writes into it
                if run_folder.holds_run(out):
                    if not overwrite:
                        raise RunFolderExists(f"{out} holds a run ({run_folder.describe_status(out)}): continue "
                                              f"it with --resume {out}, or replace it with --overwrite")
                    aside = run_folder.move_aside(out)
                    print(f"moved the run that was in {out} aside to {aside}", file=sys.stderr)
        parallel.barrier("run folder judged")  # every process judged it before process 0 writes
    trainer, sweep = make_trainer(config, labels, seeds)
    with _guard() as g, (contextlib.nullcontext() if out is None else folder_lock.held(out)):
        return _train(trainer, sweep, config, g, out, checkpoint_every, resume, progress, stop_on_divergence,
                      nonfinite_mode, logger)


def _train(trainer, sweep, config, g, out, checkpoint_every, resume, progress, stop_on_divergence, nonfinite_mode,
           logger):
    checkpointer, start = None, None
    if out is not None:
        checkpointer, start = restore.open_run_folder(trainer, sweep, config, out, resume)
        g.track(out)
    if callable(logger) and not hasattr(logger, "chunk"):
        logger = logger()
    try:
        result = driver.run_sweep(trainer, sweep, progress=progress, checkpointer=checkpointer,
                                     checkpoint_every=checkpoint_every, start=start,
                                     stop_on_divergence=stop_on_divergence, nonfinite_mode=nonfinite_mode,
                                     eval_episodes=config.eval_episodes, logger=logger)
        if out is not None:
            g.set_phase("writing files")
            run_folder.write_training(out, config, sweep, result)
        if config.eval_episodes:
            g.set_phase("evaluation")
            result.evaluation = evaluate_runs.evaluate_sweep(trainer, result.state, sweep, config.eval_episodes)
            if out is not None:
                g.set_phase("writing files")
                evaluate_runs.write_scores(out, config.env, result.evaluation, sweep.labels, sweep.seeds,
                                        config.eval_episodes, config.steps, config.ant_mass,
                                        contexts=trainer.contexts)
                run_folder.add_evaluation(out, result.evaluation, result.nonfinite_at < 0)
    except guard.Interrupted as err:
        if out is not None:
            g.mark_interrupted(err)
        raise
    except BaseException as err:
        if out is not None:
            g.finish(out, "failed", sweep_lib.failure_reason(err))
        raise
    finally:
        if logger is not None:
            logger.close()
    if out is not None:
        files.write_manifest(out)  # last: the checksums its readers verify
        g.finish(out)
    return result


# ---- a trained policy ------------------------------------------------------------------------------

class Episode(struct.PyTreeNode):
    """One evaluation episode (Algorithm 2)."""

    episode_return: jax.Array  # () undiscounted return
    length: jax.Array  # () steps until it ended
    latent: jax.Array  # (latent_size,) the latent held at its end
    info: dict  # the env's per-step measures, episode means (Ant: forward_velocity)
    latent_steps: jax.Array  # (STEP_LATENTS, latent_size) the latent acted on at the first steps
    physics: Any = None  # with record_states: the env's physics before the first step and after each, (T + 1, ...)


class Policy(struct.PyTreeNode):
    """One trained run: its parameters (a pytree: `jax.vmap` over stacked policies works) and what
    it needs to act. Load with `load_policy`."""

    params: AgentParams
    eval_key: jax.Array  # the run's evaluation key (`evaluation.eval_keys`)
    agent: AgentDef = struct.field(pytree_node=False)
    method: Method = struct.field(pytree_node=False)  # specialised: Python floats
    list_size: int = struct.field(pytree_node=False)  # h
    label: str = struct.field(pytree_node=False)
    seed: int = struct.field(pytree_node=False)

    def latent(self, context_list) -> jax.Array:
        """The latent of a context list: a `buffer.Transition` with fields (..., h, ...), or an
        (..., h, 2 obs + act) array of (s, a, s') rows. An empty list (h = 0) gives 0."""
        o, a = self.agent.obs_size, self.agent.action_size
        if not isinstance(context_list, Transition):
            x = jnp.asarray(context_list, jnp.float32)
            context_list = Transition(obs=x[..., :o], action=x[..., o:o + a], reward=x[..., 0],
                                      next_obs=x[..., o + a:2 * o + a], terminated=x[..., 0] > 0,
                                      context=x[..., 0])
        valid = jnp.ones(context_list.reward.shape[:-1], bool) & (context_list.reward.shape[-1] > 0)
        return self.agent.latent(self.params.encoder, context_list, valid)

    def act(self, obs, context_list_or_latent, key, context=None) -> jax.Array:
        """A sampled action in [-1, 1] for observation `obs`. The second argument is a context list
        (see `latent`) or a latent (an array whose last axis is the latent size); `context` is the
        true context (its value, or (d,) for a run of d context features), which only `explicit`
        reads; None gives it zeros."""
        if context is None:
            context = jnp.zeros(jnp.shape(obs)[:-1] + ((self.agent.context_size,) if self.agent.context_size > 1 else ()))
        x = context_list_or_latent
        is_latent = not isinstance(x, Transition) and jnp.shape(x)[-1:] == (self.agent.encoder_cfg.latent_size,)
        latent = jnp.asarray(x, jnp.float32) if is_latent else self.latent(x)
        s = self.agent.augment(jnp.asarray(obs, jnp.float32), jnp.asarray(context, jnp.float32), latent, self.method)
        return self.agent.policy(self.params.actor, s, key)[0]

    def episode(self, env, context, key, random: bool = False, record_states: bool = False) -> Episode:
        """One evaluation episode at `context` (any value, inside C_eval or not), as the evaluation
        runs it; `evaluation.episode_key(self.eval_key, i, e, E)` reproduces episode e of eval
        context i of the saved scores. `record_states` keeps every step's physics (rendering)."""
        run = evaluation.make_episode(env, self.agent, self.list_size, self.method, record_states=record_states)
        out = run(self.params, self.method, jnp.asarray(context, jnp.float32), key, random)
        return Episode(*out[:5], physics=out[5] if record_states else None)


def load_policy(run_dir: str, method: str | None = None, seed: int | None = None) -> Policy:
    """One trained run of a run folder: `method` (a label) and `seed` pick it (either may be left
    out where the folder holds one). Raises ValueError naming what the folder holds."""
    trainer, sweep, _ = restore.load_run(run_dir)
    runs = [i for i in range(sweep.runs) if (method is None or sweep.labels[i] == method)
            and (seed is None or sweep.seeds[i] == seed)]
    if len(runs) != 1:
        held = ", ".join(f"{l} seed {s}" for l, s in zip(sweep.labels, sweep.seeds))
        raise ValueError(f"{run_dir}: method={method!r}, seed={seed!r} picks {len(runs)} runs; it holds {held}")
    i = runs[0]
    state = restore.restore_state(trainer, sweep, run_dir)
    label, run_seed = sweep.labels[i], sweep.seeds[i]
    name, options = methods.parse_label(label, encoder_grad=trainer.config.encoder_grad,
                                        predictive_variant=trainer.config.predictive_variant,
                                        explicit_context=trainer.config.explicit_context)
    method_flags = methods.specialise(methods.make_method(name, trainer.contexts, **options))
    params = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[i]), state.agent.params)
    return Policy(params=params, eval_key=evaluation.eval_keys([run_seed])[0], agent=trainer.agent,
                  method=method_flags, list_size=trainer.config.encoder.context_list_size, label=label,
                  seed=run_seed)


def evaluate_sweep(source, episodes: int = 20, random_seeds: Sequence[int] = ()):
    """Zero-shot evaluation on C_eval of `source`: a `SweepResult` of `train_sweep`, or a run
    folder (its latest checkpoint). Returns an `evaluation.Evaluation` (and the random reference's,
    with `random_seeds`)."""
    trainer, sweep, state = _trained(source)
    return evaluate_runs.evaluate_sweep(trainer, state, sweep, episodes, random_seeds)


def evaluate_interventions(source, episodes: int = 20):
    """`evaluate_sweep` and the latent interventions of `source` (a `SweepResult` or a run folder):
    (the Evaluation, condition -> Evaluation with the latent held, `evaluation.INTERVENTIONS`)."""
    trainer, sweep, state = _trained(source)
    inferred = evaluate_runs.evaluate_sweep(trainer, state, sweep, episodes)
    return inferred, evaluate_runs.evaluate_interventions(trainer, state, sweep, episodes, inferred)


def _trained(source):
    """(trainer, sweep, final state) of a `SweepResult` or a run folder (its latest checkpoint)."""
    if isinstance(source, (str, os.PathLike)):
        trainer, sweep, _ = restore.load_run(str(source))
        return trainer, sweep, restore.restore_state(trainer, sweep, str(source))
    return source.trainer, source.sweep, source.state


def reproduce_grid(envs: Sequence[str], out: str, seeds: int = 10, episodes: int = 20,
              methods: Sequence[str] = ("hidden", "explicit", "predictive", "jcpl", "default"),
              reps: int = 2000, workers: int | None = 0, interventions: bool = True, **config) -> list[dict]:
    """The paper's grid (`python -m jcpl_jax.reproduce`) from Python: every method x seed of each env,
    references, measures, tables and figures into `out`; returns each env's summary. `config`:
    RunConfig fields shared by every env (steps=..., sac=SACConfig(...))."""
    from jcpl_jax.running import grid

    configs = {e: RunConfig(env=e, seeds=seeds, eval_episodes=episodes, **config) for e in envs}
    for c in configs.values():
        validate(c)
    settings = grid.GridSettings(out=out, labels=tuple(methods), seeds=seeds, episodes=episodes, reps=reps,
                                 workers=workers, interventions=interventions)
    os.makedirs(out, exist_ok=True)
    with _guard() as g:
        summaries, timings = grid.run_grid(configs, settings, g)
    grid.write_overview(out, summaries, timings, sum(timings.values()))
    return summaries


def _guard():
    """The command's guard where one is running, else one of the API's own (an interrupt is
    raised as `guard.Interrupted`, never an exit: a notebook must survive it)."""
    g = guard.active()
    return guard.RunGuard(hard_exit=False) if g is None else contextlib.nullcontext(g)
