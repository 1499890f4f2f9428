"""Algorithm 2 of the paper: zero-shot evaluation on C_eval (the `evaluate` command line is `evaluate.py`).

Each evaluation episode starts with latent l = 0 and an empty context list, and uses only its
own transitions (never the training replay). Every step: act on s + [c] + [l] with a sampled
(stochastic) action, as the authors' code does; step; append (s, a, s') to the list; then
l = psi(list): the mean embedding of the whole list while it holds at most h transitions, else of
h transitions drawn uniformly with replacement from it. Since psi averages per-transition
embeddings, the list is kept as embeddings, (T, latent) per episode.

One compiled call evaluates a whole sweep: vmapped over runs x eval contexts x episodes.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jcpl_jax import envs
from jcpl_jax.algorithm import agent as agent_lib
from jcpl_jax.algorithm import methods
from jcpl_jax.algorithm.methods import is_off, Method

EVAL_STREAM = 0x5EED_E7A1  # folded into a run's seed: evaluation never reuses training randomness


class Evaluation(NamedTuple):
    returns: jax.Array  # (runs, contexts, episodes) undiscounted episodic return
    lengths: jax.Array  # (runs, contexts, episodes) steps until the episode ended
    latents: jax.Array  # (runs, contexts, episodes, latent) the latent held at the episode's end
    trace: jax.Array | None  # (runs, contexts, episodes, T, latent) latent acted on at each step
    info: dict  # name -> (runs, contexts, episodes) episode mean of the env's per-step measure
    #             (Ant: forward_velocity, m/s)
    latent_steps: jax.Array  # (runs, contexts, STEP_LATENTS, latent) latent acted on at each of the first
    #                          steps of each context's first episode, the initial 0 included, NaN after
    #                          the episode ended (Table 4, the authors' protocol)


class EpisodeCarry(NamedTuple):
    """What one evaluation episode carries from step to step."""

    env: object  # EnvState of the instance
    embeddings: jax.Array  # (T, L) psi's embedding of each transition so far (the context list)
    embedding_sum: jax.Array  # (L,) their sum
    latent: jax.Array  # (L,) the latent the next step acts on
    episode_return: jax.Array  # () undiscounted return so far
    info: dict  # name -> () sum of the env's per-step measure so far
    alive: jax.Array  # () bool: the episode has not ended


STEP_LATENTS = 20  # per-step latents kept from one episode per context (the authors' Table 4 script)


def eval_keys(seeds: Sequence[int]) -> jax.Array:
    return jnp.stack([jax.random.fold_in(jax.random.PRNGKey(s), EVAL_STREAM) for s in seeds])


def make_episode(env, agent: agent_lib.AgentDef, list_size: int, static_method: Method | None = None,
                 trace: bool = False, record_states: bool = False, hold_latent: bool = False):
    """`episode(params, method, context, key, random[, held]) -> (return, length, latent at the end,
    info means, per-step latents[, latents at every step][, physics])`: one evaluation episode of
    Algorithm 2 for one run. `record_states` also returns the env's physics before the first step
    and after every step, stacked (T + 1, ...) (for rendering).

    `random` (() bool, traced) replaces the policy's action with a uniform one (the `random`
    reference, as a mode of the same program). `hold_latent`: the episode takes `held` (latent,)
    and acts on it from the first step to the last, never inferring one (the interventions of
    `interventions`). Jittable and vmappable.
    """
    static = None if static_method is None else methods.specialise(static_method)
    T, L = env.episode_length, agent.encoder_cfg.latent_size

    def episode(params: agent_lib.AgentParams, method: Method, context, key, random=False, held=None):
        method = method if static is None else static
        uses_latent = not is_off(method.use_latent) and not hold_latent
        k_reset, k_steps = jax.random.split(key)
        state = envs.reset_for_step(env, k_reset, context)

        def step(carry: EpisodeCarry, xs):
            t, key = xs
            k_act, k_list = jax.random.split(key)
            state, latent = carry.env, carry.latent
            s = agent.augment(state.obs, context, latent, method)
            action = jnp.where(random, jax.random.uniform(k_act, (env.action_size,), minval=-1.0, maxval=1.0),
                               agent.policy(params.actor, s, k_act)[0])
            nxt = env.step(state, action, context)
            embeddings, embedding_sum = carry.embeddings, carry.embedding_sum
            if uses_latent:
                e = agent.encoder.apply(params.encoder, state.obs, action, nxt.obs)  # (L,)
                embeddings = embeddings.at[t].set(e)
                embedding_sum = embedding_sum + e
                n = t + 1  # transitions in this episode's list
                drawn = jax.random.randint(k_list, (list_size,), 0, n)
                latent = jnp.where(n <= list_size, embedding_sum / n, jnp.mean(embeddings[drawn], 0))
            alive = carry.alive
            per_step = (alive.astype(jnp.int32), carry.latent, latent, alive) + ((nxt.physics,) if record_states else ())
            return EpisodeCarry(
                env=nxt, embeddings=embeddings, embedding_sum=embedding_sum, latent=latent,
                episode_return=carry.episode_return + jnp.where(alive, nxt.reward, 0.0),
                info={k: v + jnp.where(alive, nxt.info[k], 0.0) for k, v in carry.info.items()},
                alive=alive & ~nxt.done), per_step

        zero = jnp.zeros((L,))
        carry = EpisodeCarry(env=state, embeddings=jnp.zeros((T, L)), embedding_sum=zero,
                             latent=jnp.asarray(held, jnp.float32) if hold_latent else zero,
                             episode_return=jnp.zeros(()), info={k: jnp.zeros((), jnp.float32) for k in state.info},
                             alive=jnp.ones((), bool))
        carry, (length_inc, acted_on, holding, alive, *physics) = jax.lax.scan(
            step, carry, (jnp.arange(T), jax.random.split(k_steps, T)))
        # the latent held when the episode ended (its last alive step)
        length = jnp.sum(length_inc)
        info_mean = {k: v / length for k, v in carry.info.items()}
        steps = jnp.where(alive[:STEP_LATENTS, None], acted_on[:STEP_LATENTS], jnp.nan)  # NaN once it ended
        out = (carry.episode_return, length, holding[length - 1], info_mean, steps) + ((acted_on,) if trace else ())
        if record_states:
            out += (jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), state.physics, physics[0]),)
        return out

    return episode


def episode_key(run_key: jax.Array, context_index, episode, episodes: int) -> jax.Array:
    """The key of one evaluation episode: the run's eval key, folded with the context's index, split
    into `episodes` (what `make_evaluator` gives episode `episode` of context `context_index`)."""
    return jax.random.split(jax.random.fold_in(run_key, context_index), episodes)[episode]


def make_evaluator(env, agent: agent_lib.AgentDef, episodes: int, list_size: int,
                   static_method: Method | None = None, trace: bool = False,
                   runs_axis=None, hold_latent: bool = False):
    """`evaluate(params, method, contexts, keys, random[, held]) -> Evaluation`, vmapped over runs
    (and sharded over `runs_axis`'s devices, if given); not jitted (`programs.Trainer` compiles it).

    params / method / keys / random carry a leading runs axis; `contexts` (C,) is shared by all runs.
    `random` (runs,) bool: rows that act uniformly at random (the `random` reference) instead of by
    their policy. `trace` also returns the latent acted on at every step (for tests and plots:
    memory grows with the episode length). `hold_latent`: `held` (runs, C, latent) is the latent
    each run acts on at each context, held for every step of every episode there.
    """
    episode = make_episode(env, agent, list_size, static_method, trace, hold_latent=hold_latent)

    def per_run(params, method, contexts, key, random, *held):  # held: (C, latent) with hold_latent, else none
        # the C x episodes episodes as one vmapped axis, not a vmap over contexts of one over
        # episodes: each vmap level batches the episode's scan (the env step inside) once more
        c, e = contexts.shape[0], episodes
        context_index, episode_index = jnp.repeat(jnp.arange(c), e), jnp.tile(jnp.arange(e), c)  # (C * E,)
        keys = jax.vmap(lambda i, j: episode_key(key, i, j, e))(context_index, episode_index)
        out = jax.vmap(episode, (None, None, 0, 0, None) + (0,) * len(held))(
            params, method, contexts[context_index], keys, random, *(h[context_index] for h in held))
        return jax.tree.map(lambda x: x.reshape((c, e) + x.shape[1:]), out)

    batched = (True, True, False, True, True) + ((True,) if hold_latent else ())
    over_runs = (runs_axis.map(per_run, batched) if runs_axis is not None
                 else jax.vmap(per_run, in_axes=tuple(0 if b else None for b in batched)))

    def evaluate(params, method, contexts, keys, random, *held) -> Evaluation:
        out = over_runs(params, method, contexts, keys, random, *held)
        return Evaluation(out[0], out[1], out[2], out[5] if trace else None, out[3], out[4][:, :, 0])

    return evaluate


# ---- interventions: does the policy act on a latent that carries the context? -----------------
INTERVENTIONS = ("own", "swapped", "mean")  # latents held fixed from the first step, beside `inferred`


def held_latents(latents: np.ndarray) -> dict[str, np.ndarray]:
    """The latent each intervention holds, per run and eval context, from the latents at the
    episodes' ends of an ordinary evaluation (runs, C, episodes, L): `own`, the run's mean latent at
    that context; `swapped`, its mean latent at the mirrored context (index C - 1 - i: the lightest
    mass gets the heaviest's latent); `mean`, its mean latent over every eval context.
    Returns condition -> (runs, C, L)."""
    own = np.asarray(latents, np.float32).mean(2)
    mean = np.broadcast_to(own.mean(1, keepdims=True), own.shape)
    return {"own": own, "swapped": own[:, ::-1], "mean": np.ascontiguousarray(mean)}


