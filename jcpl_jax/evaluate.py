"""Algorithm 2 of the paper: zero-shot evaluation on C_eval, and the `evaluate` CLI.

Each evaluation episode starts with latent l = 0 and an empty context list, and uses only its
own transitions (never the training replay). Every step: act on s + [c] + [l] with a sampled
(stochastic) action, as the authors' code does; step; append (s, a, s') to the list; then
l = psi(list): the mean embedding of the whole list while it holds at most h transitions, else of
h transitions drawn uniformly with replacement from it. Since psi averages per-transition
embeddings, the list is kept as embeddings, (T, latent) per episode.

One compiled call evaluates a whole sweep: vmapped over runs x eval contexts x episodes.

    python -m jcpl_jax.evaluate RUN_DIR                 # re-evaluate a trained run from its checkpoint
    python -m jcpl_jax.evaluate --random --env pendulum --out DIR   # the `random` reference
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jcpl_jax import agent as agent_lib
from jcpl_jax import contexts as contexts_lib
from jcpl_jax import envs, methods, results
from jcpl_jax.methods import Method, is_off
from jcpl_jax.parallel import RunsAxis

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


STEP_LATENTS = 20  # per-step latents kept from one episode per context (the authors' Table 4 script)


def eval_keys(seeds: Sequence[int]) -> jax.Array:
    return jnp.stack([jax.random.fold_in(jax.random.PRNGKey(s), EVAL_STREAM) for s in seeds])


def make_evaluator(env, agent: agent_lib.AgentDef, episodes: int, list_size: int,
                   static_method: Method | None = None, random_policy: bool = False,
                   trace: bool = False, runs_axis: RunsAxis | None = None):
    """`evaluate(params, method, contexts, keys) -> Evaluation`, jitted, vmapped over runs
    (and sharded over `runs_axis`'s devices, if given).

    params / method / keys carry a leading runs axis; `contexts` (C,) is shared by all runs.
    `random_policy` acts uniformly at random (the `random` reference); `trace` also returns the
    latent acted on at every step (for tests and plots: memory grows with the episode length).
    """
    static = None if static_method is None else methods.specialise(static_method)
    T, L = env.episode_length, agent.encoder_cfg.latent_size

    def episode(params: agent_lib.AgentParams, method: Method, context, key):
        method = method if static is None else static
        uses_latent = not (random_policy or is_off(method.use_latent))
        k_reset, k_steps = jax.random.split(key)
        state = env.reset(k_reset, context)

        def step(carry, xs):
            state, emb, emb_sum, latent, ret, info, alive = carry
            t, key = xs
            k_act, k_list = jax.random.split(key)
            if random_policy:
                action = jax.random.uniform(k_act, (env.action_size,), minval=-1.0, maxval=1.0)
            else:
                s = agent.augment(state.obs, context, latent, method)
                action = agent.policy(params.actor, s, k_act)[0]
            nxt = env.step(state, action, context)
            acted_on = latent
            if uses_latent:
                e = agent.encoder.apply(params.encoder, state.obs, action, nxt.obs)  # (L,)
                emb = emb.at[t].set(e)
                emb_sum = emb_sum + e
                n = t + 1  # transitions in this episode's list
                drawn = jax.random.randint(k_list, (list_size,), 0, n)
                latent = jnp.where(n <= list_size, emb_sum / n, jnp.mean(emb[drawn], 0))
            ret = ret + jnp.where(alive, nxt.reward, 0.0)
            info = {k: v + jnp.where(alive, nxt.info[k], 0.0) for k, v in info.items()}
            alive_after = alive & ~nxt.done
            length_inc = alive.astype(jnp.int32)
            return (nxt, emb, emb_sum, latent, ret, info, alive_after), (length_inc, acted_on, latent, alive)

        zero = jnp.zeros((L,))
        info = {k: jnp.zeros((), jnp.float32) for k in state.info}
        carry = (state, jnp.zeros((T, L)), zero, zero, jnp.zeros(()), info, jnp.ones((), bool))
        carry, (length_inc, acted_on, held, alive) = jax.lax.scan(
            step, carry, (jnp.arange(T), jax.random.split(k_steps, T)))
        # the latent held when the episode ended (its last alive step)
        length = jnp.sum(length_inc)
        info_mean = {k: v / length for k, v in carry[5].items()}
        steps = jnp.where(alive[:STEP_LATENTS, None], acted_on[:STEP_LATENTS], jnp.nan)  # NaN once it ended
        out = (carry[4], length, held[length - 1], info_mean, steps)
        return out + ((acted_on,) if trace else ())

    def per_run(params, method, contexts, key):
        c_keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(contexts.shape[0]))

        def per_context(context, key):
            keys = jax.random.split(key, episodes)
            return jax.vmap(episode, (None, None, None, 0))(params, method, context, keys)
        return jax.vmap(per_context)(contexts, c_keys)

    over_runs = (runs_axis or RunsAxis([jax.devices()[0]])).map(per_run, (True, True, False, True))

    @jax.jit
    def evaluate(params, method, contexts, keys) -> Evaluation:
        out = over_runs(params, method, contexts, keys)
        return Evaluation(out[0], out[1], out[2], out[5] if trace else None, out[3], out[4][:, :, 0])

    return evaluate


def evaluate_sweep(trainer, state, sweep, episodes: int, contexts=None) -> Evaluation:
    """Evaluates every run of a trained sweep (`trainer`, final `state`) on C_eval (host arrays,
    padded runs dropped)."""
    cs = trainer.contexts
    contexts = np.asarray(cs.eval if contexts is None else contexts, np.float32)
    evaluator = make_evaluator(trainer.env, trainer.agent, episodes, trainer.config.encoder.context_list_size,
                               static_method=trainer.static_method, runs_axis=trainer.runs)
    keys = trainer.runs.put(np.asarray(eval_keys(sweep.seeds + sweep.seeds[-1:] * sweep.padding)))
    out = trainer.runs.host(evaluator(state.agent.params, state.method, jnp.asarray(contexts), keys))
    return jax.tree.map(lambda x: x[:sweep.runs], out)


def evaluate_random(env_name: str, seeds: Sequence[int], episodes: int, ant_mass: str = "relative") -> Evaluation:
    """The `random` reference: uniform random actions, through the same evaluation code."""
    from jcpl_jax.config import RunConfig

    config = RunConfig(env=env_name, ant_mass=ant_mass)
    env = envs.from_config(config)
    agent = agent_lib.AgentDef.for_env(env, config.sac, config.encoder)
    method = methods.make_method("hidden", env.contexts)
    runs = len(seeds)
    params = jax.vmap(lambda k: agent_lib.init(agent, k, method).params)(
        jax.random.split(jax.random.PRNGKey(0), runs))
    evaluator = make_evaluator(env, agent, episodes, config.encoder.context_list_size,
                               static_method=method, random_policy=True)
    return evaluator(params, methods.stack([method] * runs), jnp.asarray(env.contexts.eval, jnp.float32),
                     eval_keys(seeds))


def write_scores(out: str, env_name: str, evaluation: Evaluation, labels: Sequence[str],
                 seeds: Sequence[int], episodes: int, steps: int | None, ant_mass: str = "relative") -> None:
    """`scores.npz` (returns per run, context, episode, and the env's per-episode measures such as
    Ant's `forward_velocity`) and `latents.npz` of one evaluation."""
    cs = envs.make(env_name).contexts
    meta = dict(env=np.array(env_name), contexts=np.asarray(cs.eval, np.float32),
                interpolation=contexts_lib.interpolation_mask(cs.eval, cs.train),
                methods=np.array(list(labels)), seeds=np.asarray(seeds), episodes=np.int64(episodes),
                train_steps=np.int64(-1 if steps is None else steps), ant_mass=np.array(ant_mass))
    info = {k: np.asarray(v) for k, v in evaluation.info.items()}
    results.write_npz(os.path.join(out, "scores.npz"), returns=np.asarray(evaluation.returns),
                      lengths=np.asarray(evaluation.lengths), **info, **meta)
    results.write_npz(os.path.join(out, "latents.npz"), latents=np.asarray(evaluation.latents),
                      latent_steps=np.asarray(evaluation.latent_steps), **meta)


# ---- the command line ---------------------------------------------------------------------------

def _parser() -> argparse.ArgumentParser:
    from jcpl_jax.config import OneLineParser

    p = OneLineParser(prog="python -m jcpl_jax.evaluate",
                      description="Zero-shot evaluation (Algorithm 2) of a trained run, or the random reference.")
    p.add_argument("run_dir", nargs="?", help="a run folder written by `python -m jcpl_jax.train`")
    p.add_argument("--episodes", type=int, default=20, help="episodes per eval context (default: %(default)s)")
    p.add_argument("--random", action="store_true", help="evaluate the uniform random policy (the `random` reference)")
    p.add_argument("--env", default=None, help="environment, with --random")
    p.add_argument("--seeds", type=int, default=10, help="seeds of the random reference (default: %(default)s)")
    p.add_argument("--out", default=None, help="output folder of the random reference")
    p.add_argument("--ant-mass", default="relative", choices=envs.ANT_MASS_MODES,
                   help="Ant's torso-mass mode, with --random (default: %(default)s)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.episodes <= 0:
        parser.error(f"--episodes must be positive, got {args.episodes}")
    if args.random:
        if args.env not in envs.REGISTRY:
            parser.error(f"--random needs --env, one of: {', '.join(envs.REGISTRY)} (got {args.env!r})")
        if args.seeds <= 0:
            parser.error(f"--seeds must be positive, got {args.seeds}")
        out = args.out or os.path.join("runs", f"{args.env}-random")
        seeds = list(range(args.seeds))
        try:
            os.makedirs(out, exist_ok=True)
            results.check_writable(out)
        except OSError as err:
            parser.error(f"cannot write {out}: {err.strerror or err}")
        write_scores(out, args.env, evaluate_random(args.env, seeds, args.episodes, args.ant_mass),
                     ["random"] * len(seeds), seeds, args.episodes, None, args.ant_mass)
        print(f"random reference of {args.env} written to {out}", file=sys.stderr)
        return 0
    if args.run_dir is None:
        parser.error("give a RUN_DIR to re-evaluate, or --random --env ENV")
    from jcpl_jax import sweep as sweep_lib

    try:
        trainer, sweep, _ = sweep_lib.load_run(args.run_dir)
        status = results.get_status(args.run_dir)
        if status != "finished":
            raise ValueError(f"{args.run_dir} has not finished training (status: {status}); "
                             f"resume it with: python -m jcpl_jax.train --resume {args.run_dir}")
        state = sweep_lib.restore_state(trainer, sweep, args.run_dir)
    except (FileNotFoundError, ValueError) as err:
        parser.error(str(err))
    evaluation = evaluate_sweep(trainer, state, sweep, args.episodes)
    try:
        write_scores(args.run_dir, trainer.config.env, evaluation, sweep.labels, sweep.seeds, args.episodes,
                     trainer.config.steps, trainer.config.ant_mass)
    except OSError as err:
        parser.exit(1, f"{parser.prog}: error: cannot write scores into {args.run_dir}: {err.strerror or err}\n")
    print(f"scores written to {os.path.join(args.run_dir, 'scores.npz')}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
