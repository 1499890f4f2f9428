"""Zero-shot evaluation of trained sweeps (Algorithm 2, `evaluation`, run by the compiled
programs of a `programs.Trainer`) and its files: scores.npz and latents.npz of a run folder.

One compiled call evaluates a whole sweep: vmapped over runs x eval contexts x episodes; the
`random` reference rides along as more rows of the same program; the latent interventions
(`evaluate_interventions`) are a second program that holds each run's latent fixed.
"""

from __future__ import annotations

import os
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jcpl_jax import contexts as contexts_lib
from jcpl_jax import envs, faults, files
from jcpl_jax.algorithm import agent as agent_lib
from jcpl_jax.algorithm import methods
from jcpl_jax.algorithm.evaluation import eval_keys, Evaluation, held_latents, make_evaluator


def eval_rows(rows: int, random_rows: int, devices: int) -> int:
    """The evaluator's runs for a sweep of `rows` (padding included) and `random_rows` of the random
    reference: padded to a multiple of the devices (what `evaluate_sweep` compiles and runs)."""
    return rows + random_rows + (-(rows + random_rows) % devices)


def evaluate_sweep(trainer, state, sweep, episodes: int, random_seeds: Sequence[int] = ()) -> Evaluation:
    """Evaluates every run of a trained sweep (`trainer`, final `state`) on C_eval (host arrays,
    padded runs dropped). With `random_seeds`, the same compiled program also evaluates the
    `random` reference, one row per seed, returned as a second Evaluation."""
    rows = sweep.runs + sweep.padding
    n_random = len(random_seeds)
    extra = eval_rows(rows, n_random, trainer.runs.size) - rows  # 0 without random rows: rows are padded
    params, method = state.agent.params, state.method
    if extra:
        params, method = trainer.runs.grow((params, method), extra)
    seeds = sweep.seeds + sweep.seeds[-1:] * sweep.padding + list(random_seeds) + [0] * (extra - n_random)
    keys = trainer.runs.put(np.asarray(eval_keys(seeds)))
    random = trainer.runs.put(np.arange(rows + extra) >= rows)
    contexts = jnp.asarray(trainer.contexts.eval, jnp.float32)
    evaluate = trainer.compiled_evaluator(episodes, rows + extra)
    faults.point("evaluation")
    out = trainer.runs.host(evaluate(params, method, contexts, keys, random))
    trained = jax.tree.map(lambda x: x[:sweep.runs], out)
    if not n_random:
        return trained
    return trained, jax.tree.map(lambda x: x[rows:rows + n_random], out)


def evaluate_random(env_name: str, seeds: Sequence[int], episodes: int, ant_mass: str = "relative") -> Evaluation:
    """The `random` reference alone: uniform random actions, through the same evaluation program."""
    from jcpl_jax.config import RunConfig

    config = RunConfig(env=env_name, ant_mass=ant_mass)
    env = envs.from_config(config)
    agent = agent_lib.AgentDef.for_env(env, config.sac, config.encoder)
    method = methods.make_method("hidden", env.contexts)
    runs = len(seeds)
    params = jax.vmap(lambda k: agent_lib.init(agent, k, method).params)(
        jax.random.split(jax.random.PRNGKey(0), runs))
    evaluate = jax.jit(make_evaluator(env, agent, episodes, config.encoder.context_list_size, static_method=method))
    return evaluate(params, methods.stack([method] * runs), jnp.asarray(env.contexts.eval, jnp.float32),
                    eval_keys(seeds), jnp.ones((runs,), bool))


def write_scores(out: str, env_name: str, evaluation: Evaluation, labels: Sequence[str],
                 seeds: Sequence[int], episodes: int, steps: int | None, ant_mass: str = "relative",
                 interventions: dict[str, Evaluation] | None = None, contexts=None) -> None:
    """`scores.npz` (returns per run, context, episode, and the env's per-episode measures such as
    Ant's `forward_velocity`) and `latents.npz` of one evaluation; with `interventions`
    (`evaluate_interventions`), also `returns_<condition>` (and `<measure>_<condition>`) of each.
    `contexts`: the run's `ContextSet` (`envs.contexts_for(config)`), the env's paper set if None."""
    cs = envs.contexts_of(env_name) if contexts is None else contexts
    meta = dict(env=np.array(env_name), contexts=np.asarray(cs.eval, np.float32),
                feature=np.array(cs.feature), train_contexts=np.asarray(cs.train, np.float32),
                interpolation=contexts_lib.interpolation_mask(cs.eval, cs.train),
                methods=np.array(list(labels)), seeds=np.asarray(seeds), episodes=np.int64(episodes),
                train_steps=np.int64(-1 if steps is None else steps), ant_mass=np.array(ant_mass))
    info = {k: np.asarray(v) for k, v in evaluation.info.items()}
    for condition, ev in (interventions or {}).items():
        info[f"returns_{condition}"] = np.asarray(ev.returns)
        info.update({f"{k}_{condition}": np.asarray(v) for k, v in ev.info.items()})
    files.write_npz(os.path.join(out, "scores.npz"), returns=np.asarray(evaluation.returns),
                      lengths=np.asarray(evaluation.lengths), **info, **meta)
    files.write_npz(os.path.join(out, "latents.npz"), latents=np.asarray(evaluation.latents),
                      latent_steps=np.asarray(evaluation.latent_steps), **meta)


def evaluate_interventions(trainer, state, sweep, episodes: int, inferred: Evaluation) -> dict[str, Evaluation]:
    """Every run of a trained sweep on C_eval again, under each of INTERVENTIONS: its latent held
    at `held_latents(inferred.latents)` from the first step (no inference). The episodes' keys are
    those of `evaluate_sweep`, so each episode differs from its `inferred` twin by the latent alone
    (paired differences). Returns condition -> Evaluation (host arrays, padded runs dropped)."""
    rows = sweep.runs + sweep.padding
    params, method = state.agent.params, state.method
    seeds = sweep.seeds + sweep.seeds[-1:] * sweep.padding
    keys = trainer.runs.put(np.asarray(eval_keys(seeds)))
    random = trainer.runs.put(np.zeros((rows,), bool))
    contexts = jnp.asarray(trainer.contexts.eval, jnp.float32)
    evaluate = trainer.compiled_evaluator(episodes, rows, hold_latent=True)
    out = {}
    for condition, held in held_latents(inferred.latents).items():
        held = np.concatenate([held, np.zeros((sweep.padding,) + held.shape[1:], np.float32)])
        faults.point("evaluation")
        ev = trainer.runs.host(evaluate(params, method, contexts, keys, random, trainer.runs.put(held)))
        out[condition] = jax.tree.map(lambda x: x[:sweep.runs], ev)
    return out
