"""Seconds to trace and compile each program of a sweep, as `python -m jcpl_jax.reproduce` builds them.

    python experiments/compile_times.py --envs pendulum ant --methods hidden explicit predictive jcpl default

Per env: the traced-method trainer of the paper's grid (one program for every method) and, for
comparison, a trainer specialised to the first method alone; for each, lower + compile seconds of
`init`, `warmup`, `learn_chunk` and the evaluator. No compilation cache is read or written
(`jax_compilation_cache_dir` is left unset), so every figure is a cold compile. Prints a table.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jcpl_jax import evaluation, programs, xla_options  # noqa: E402
from jcpl_jax import sweep as sweep_lib  # noqa: E402
from jcpl_jax.config import RunConfig  # noqa: E402


def _compile(fn, *args) -> float:
    t0 = time.perf_counter()
    xla_options.compile(fn, *args)  # with the options the real programs compile with
    return time.perf_counter() - t0


def program_times(config: RunConfig, labels: list[str], seeds: int, static: bool) -> dict:
    method = sweep_lib.specialised(sweep_lib.make_sweep(config, labels[:1], [0])) if static else None
    trainer = programs.Trainer(config, static_method=method)
    sweep = sweep_lib.for_trainer(config, labels[:1] if static else labels, list(range(seeds)), trainer)
    inputs = sweep_lib.init_inputs(trainer, sweep)
    times = {"init": _compile(trainer.init, *inputs)}
    state = jax.eval_shape(trainer.init, *inputs)
    times["warmup"] = _compile(trainer.warmup, state)
    times["learn_chunk"] = _compile(trainer.learn_chunk, state, jnp.int32(0), jnp.int32(0))
    evaluator = jax.jit(evaluation.make_evaluator(trainer.env, trainer.agent, config.eval_episodes,
                                                  config.encoder.context_list_size,
                                                  static_method=trainer.static_method, runs_axis=trainer.runs))
    contexts = jnp.asarray(trainer.contexts.eval, jnp.float32)
    rows = sweep.runs + sweep.padding
    keys = jax.ShapeDtypeStruct((rows, 2), jnp.uint32)
    random = jax.ShapeDtypeStruct((rows,), jnp.bool_)  # rows that act at random (the reference)
    times["evaluate"] = _compile(evaluator, state.agent.params, state.method, contexts, keys, random)
    return times


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["pendulum", "ant"])
    p.add_argument("--methods", nargs="+", default=["hidden", "explicit", "predictive", "jcpl", "default"])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--sets", nargs="+", choices=["traced", "specialised"], default=["traced", "specialised"],
                   help="which program sets to compile")
    p.add_argument("--full-reset", action="store_true",
                   help="Ant's auto-reset runs brax's whole reset, as before Ant.reset_for_step (an A/B of that change)")
    args = p.parse_args(argv)
    if args.full_reset:
        from jcpl_jax.envs import ant

        ant.Ant.reset_for_step = ant.Ant.reset
    device = jax.devices()[0]
    print(f"# {getattr(device, 'device_kind', device)} ({jax.default_backend()}), jax {jax.__version__}, "
          f"{time.strftime('%Y-%m-%d')}{', full reset' if args.full_reset else ''}", flush=True)
    rows = []
    for env in args.envs:
        config = RunConfig(env=env)
        for static in [s == "specialised" for s in args.sets]:
            t = program_times(config, args.methods, args.seeds, static)
            what = args.methods[0] + " alone" if static else f"{len(args.methods)} methods traced"
            rows.append((env, what, t))
            print(env, what, {k: round(v, 1) for k, v in t.items()}, flush=True)
    print("\n| env | program set | init | warmup | learn_chunk | evaluate | total (s) |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: |")
    for env, what, t in rows:
        print(f"| {env} | {what} | " + " | ".join(f"{t[k]:.1f}" for k in ("init", "warmup", "learn_chunk", "evaluate"))
              + f" | {sum(t.values()):.1f} |")
    return 0


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    sys.exit(main())
