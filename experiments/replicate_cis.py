"""Are the CIs calibrated? The same (method, seed) runs trained twice (in two sweeps of other batch
sizes, or on two GPU models) are replicates: the same keys, but other floating-point reductions,
which RL amplifies into other trajectories. Per env and method this prints the raw-return IQM of
each and three 95% CIs of the first: the paper's (seeds x episodes as runs, stratified), the
seed-level one of rliable's stratified bootstrap (each context's seeds redrawn on their own) and
the agent-level one (whole agents redrawn, `metrics.iqm_intervals(resample="agents")`), with
whether the second's IQM falls inside each, and whether the two replicates' CIs overlap. For a
calibrated CI the replicate's point falls inside ~83% of the time (two independent estimates of
equal spread: P(|Z1 - Z2| < 1.96) for Z1 - Z2 ~ N(0, 2)), and the CIs overlap ~99%.

    python experiments/replicate_cis.py results/paper results/paper-h200
"""

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from jcpl_jax import envs  # noqa: E402
from jcpl_jax.measures import metrics, report  # noqa: E402


KINDS = ("paper", "seed, stratified", "seed, agents")


def intervals(returns: np.ndarray) -> tuple:
    """Raw-return IQM over all eval contexts with each CI of KINDS, each (point, low, high)."""
    every = {"all": np.ones(returns.shape[1], bool)}
    ci = lambda matrix, resample: metrics.iqm_intervals({"m": matrix}, every, resample=resample)["m"]["all"]
    return (ci(metrics.score_matrix(returns), "runs"), ci(metrics.seed_matrix(returns), "runs"),
            ci(metrics.seed_matrix(returns), "agents"))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("first", help="a results root written by python -m jcpl_jax.reproduce")
    p.add_argument("second", help="another one, with some of the same methods and seeds")
    args = p.parse_args()
    common = [e for e in envs.REGISTRY if all(os.path.exists(os.path.join(r, e, "train", "scores.npz"))
                                              for r in (args.first, args.second))]
    if not common:
        sys.exit(f"no env has finished sweeps under both {args.first} and {args.second}")
    print("| env | method | " + " | ".join(f"{k}: first [CI] | second" for k in KINDS) + " |")
    print("| --- | --- |" + " --- | --- |" * len(KINDS))
    inside, overlap, total = np.zeros(len(KINDS), int), np.zeros(len(KINDS), int), 0
    for env in common:
        a, b = (report.load_env(os.path.join(r, env)) for r in (args.first, args.second))
        for method in [m for m in a["returns"] if m in b["returns"]]:
            first, second = intervals(a["returns"][method]), intervals(b["returns"][method])
            hits = [x[1] <= y[0] <= x[2] for x, y in zip(first, second)]  # each kind's own point
            inside += hits
            overlap += [not (x[2] < y[1] or y[2] < x[1]) for x, y in zip(first, second)]
            total += 1
            cells = " | ".join(f"{x[0]:.1f} [{x[1]:.1f}, {x[2]:.1f}] | {y[0]:.1f}{'' if h else ' **out**'}"
                               for x, y, h in zip(first, second, hits))
            print(f"| {env} | {method} | {cells} |")
    print("\nsecond's IQM inside the first's CI (calibrated: ~83%): "
          + ", ".join(f"{k} {i}/{total}" for k, i in zip(KINDS, inside)))
    print("the two replicates' CIs overlap (calibrated: ~99%): "
          + ", ".join(f"{k} {o}/{total}" for k, o in zip(KINDS, overlap)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
