"""Do several envs' sweeps train faster on one device side by side (one host thread each) than one
after the other, as the grid trains them today?

    python tools/concurrent_envs.py --envs cartpole pendulum mountaincar --seeds 10 --steps 15000

Each env is the grid's traced program (the paper's five methods x `--seeds`); its init, warm-up
and learning programs compile first (not timed). Then the envs' training (warm-up + every learning
chunk, the metrics fetched to the host after each chunk as the driver does) runs one after the
other, then all at once from one thread per env, then one after the other again (the two
sequential figures bracket the concurrent one against drift). The programs are deterministic, so
every concurrent run must end with the sequential run's parameters to the bit (checked). A GPU
update is launch-bound (~3 us a kernel at 10 runs, docs/performance.md): if XLA runs two
programs' kernels in the gaps of one another, the concurrent wall time is below the sequential
sum; if it serialises whole executions, it is not. Prints a table; exits 1 if any parameters differ.
The loop is the driver's (`sweep.run_sweep`) without its finite check, checkpoints and progress:
run_sweep registers a process-wide `guard.RunGuard`, which threads side by side would share.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jcpl_jax.config import RunConfig  # noqa: E402
from jcpl_jax.running import sweep as sweep_lib  # noqa: E402
from jcpl_jax.running.grid import DEFAULT_METHODS  # noqa: E402
from jcpl_jax.running.programs import Trainer  # noqa: E402


def build(env: str, seeds: int, steps: int):
    """(trainer, init inputs, futures of its compiled programs) of one env's grid sweep."""
    config = RunConfig(env=env, steps=steps)
    trainer = Trainer(config)
    sweep = sweep_lib.for_trainer(config, list(DEFAULT_METHODS), list(range(seeds)), trainer)
    inputs = sweep_lib.init_inputs(trainer, sweep)
    return trainer, inputs, trainer.start_compiling(inputs)


def train(trainer: Trainer, inputs, programs) -> tuple[np.ndarray, float]:
    """Warm-up and every learning chunk; (the critic's parameters flattened, seconds)."""
    t0 = time.perf_counter()
    state = programs["init"](*inputs)
    state, _ = programs["warmup"](state)
    b = trainer.budget
    for first in range(0, b.learn_iters, b.chunk_iters):
        state, m = programs["learn_chunk"](state, jnp.int32(first), jnp.int32(min(b.chunk_iters, b.learn_iters - first)))
        jax.device_get(m)  # the driver reads every chunk's metrics
    params = np.concatenate([np.ravel(x) for x in jax.tree.leaves(jax.device_get(state.agent.params.critic))])
    return params, time.perf_counter() - t0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["cartpole", "pendulum", "mountaincar"])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--steps", type=int, default=15_000)
    args = p.parse_args(argv)
    if len(args.envs) < 2:
        p.error(f"--envs needs at least two envs to run side by side, got {args.envs}")
    print(jax.devices(), flush=True)
    t0 = time.perf_counter()
    building = {env: build(env, args.seeds, args.steps) for env in args.envs}  # every env compiles at once
    jobs = {env: (trainer, inputs, {name: f.result() for name, f in futures.items()})
            for env, (trainer, inputs, futures) in building.items()}
    print(f"compiled {len(jobs)} envs' programs in {time.perf_counter() - t0:.1f} s", flush=True)

    def sequential() -> dict:
        return {env: train(*job) for env, job in jobs.items()}

    first = sequential()
    t0 = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(len(jobs)) as pool:
        side = dict(zip(jobs, pool.map(lambda job: train(*job), jobs.values())))
    side_wall = time.perf_counter() - t0
    again = sequential()

    print(f"\n{args.seeds * len(DEFAULT_METHODS)} runs per env, {args.steps} env steps each\n")
    print("| env | alone, first (s) | alone, again (s) | side by side (s) | same parameters |")
    print("| --- | ---: | ---: | ---: | --- |")
    same = {env: np.array_equal(first[env][0], side[env][0]) and np.array_equal(first[env][0], again[env][0])
            for env in jobs}
    for env in jobs:
        print(f"| {env} | {first[env][1]:.1f} | {again[env][1]:.1f} | {side[env][1]:.1f} | {'yes' if same[env] else 'NO'} |")
    seq = [sum(t for _, t in r.values()) for r in (first, again)]
    print(f"| **all** | {seq[0]:.1f} | {seq[1]:.1f} | {side_wall:.1f} (wall) | |")
    print(f"\nside by side / one after the other: {side_wall / np.mean(seq):.2f}")
    return 0 if all(same.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
