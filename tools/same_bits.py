"""Does a setting change what a run computes? One small sweep trained and evaluated twice in one
process, first with an environment variable unset, then set, and every metric, final parameter and
evaluation array compared to the bit.

    python experiments/same_bits.py JCPL_THREEFRY_KERNEL=off --env pendulum --steps 3000

For the project's own switches, which are read at each compile (`xla_options`: JCPL_XLA_DEFAULTS,
JCPL_THREEFRY_KERNEL); JAX's and XLA's flags are read once per process and need two processes.
Each pass builds its own programs (a new `Trainer`), so nothing compiled under one setting serves
the other; the wall seconds printed include those compiles. Prints the arrays that differ (the
largest absolute difference of each) and exits 1 if any does, 0 if every bit is the same.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from jcpl_jax import api  # noqa: E402
from jcpl_jax.config import RunConfig, SACConfig  # noqa: E402


def arrays(config: RunConfig) -> tuple[dict, float]:
    """Every array a sweep of `config` ends with (path -> host array), and its wall seconds."""
    t0 = time.perf_counter()
    result = api.train_sweep(config, progress=False)
    out = {"metrics": result.metrics, "params": result.state.agent.params, "evaluation": result.evaluation}
    leaves = {jax.tree_util.keystr(path): np.asarray(leaf)
              for path, leaf in jax.tree_util.tree_leaves_with_path(out)}
    return leaves, time.perf_counter() - t0


def differences(a: dict, b: dict) -> dict:
    """path -> largest absolute difference, for the arrays that are not the same to the bit."""
    if a.keys() != b.keys():
        raise ValueError(f"the two passes ended with different arrays: {sorted(a.keys() ^ b.keys())}")
    out = {}
    for path in a:
        x, y = a[path], b[path]
        if x.shape != y.shape or x.dtype != y.dtype or x.tobytes() != y.tobytes():
            same_shape = x.shape == y.shape
            out[path] = float(np.nanmax(np.abs(x.astype(np.float64) - y.astype(np.float64)))) if same_shape else np.inf
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("setting", help="NAME=VALUE, the environment variable of the second pass")
    p.add_argument("--env", default="pendulum")
    p.add_argument("--method", default="jcpl")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--learning-starts", type=int, default=1000, help="warm-up env steps (random actions)")
    p.add_argument("--eval-episodes", type=int, default=2)
    args = p.parse_args(argv)
    name, sep, value = args.setting.partition("=")
    if not sep or not name:
        p.error(f"setting must be NAME=VALUE, got {args.setting!r}")
    config = RunConfig(env=args.env, method=args.method, seeds=args.seeds, steps=args.steps,
                       eval_episodes=args.eval_episodes, log_every=min(1000, args.steps),
                       sac=dataclasses.replace(SACConfig(), learning_starts=args.learning_starts))
    os.environ.pop(name, None)
    before, s0 = arrays(config)
    os.environ[name] = value
    after, s1 = arrays(config)
    diff = differences(before, after)
    device = getattr(jax.devices()[0], "device_kind", jax.devices()[0])
    print(f"# {device}, jax {jax.__version__}: {args.env} {args.method}, {args.seeds} seeds, {args.steps} steps; "
          f"{name} unset {s0:.1f} s, {name}={value} {s1:.1f} s (compiles included)")
    if not diff:
        print(f"every one of {len(before)} arrays the same to the bit")
        return 0
    print(f"{len(diff)} of {len(before)} arrays differ:\n| array | largest absolute difference |\n| --- | ---: |")
    for path, d in sorted(diff.items(), key=lambda kv: -kv[1]):
        print(f"| {path} | {d:.3g} |")
    return 1


if __name__ == "__main__":
    sys.exit(main())
