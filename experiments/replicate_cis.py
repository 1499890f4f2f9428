"""Are the CIs calibrated? The same (method, seed) runs trained in two different sweeps are
replicates: the same keys, but other batch sizes, so other floating-point reductions on the GPU,
which RL amplifies into other trajectories. Calibrated 95% CIs of two replicates overlap almost
always; this prints, per env and method, the raw-return IQM of each with the paper's CI (seeds x
episodes as runs) and the seed-level CI (per-seed means as runs), and whether they overlap.

    python experiments/replicate_cis.py results/paper results/ablations
"""

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from jcpl_jax import envs, metrics, report  # noqa: E402


def intervals(returns: np.ndarray) -> tuple:
    """Raw-return IQM over all eval contexts: (paper CI, seed-level CI), each (point, low, high)."""
    every = {"all": np.ones(returns.shape[1], bool)}
    return tuple(metrics.iqm_intervals({"m": matrix}, every)["m"]["all"]
                 for matrix in (metrics.score_matrix(returns), metrics.seed_matrix(returns)))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("first", help="a results root written by python -m jcpl_jax.reproduce")
    p.add_argument("second", help="another one, with some of the same methods and seeds")
    args = p.parse_args()
    common = [e for e in envs.REGISTRY if all(os.path.exists(os.path.join(r, e, "train", "scores.npz"))
                                              for r in (args.first, args.second))]
    if not common:
        sys.exit(f"no env has finished sweeps under both {args.first} and {args.second}")
    print("| env | method | first, paper CI | second, paper CI | overlap | first, seed-level CI | "
          "second, seed-level CI | overlap |\n| --- | --- | --- | --- | --- | --- | --- | --- |")
    overlaps, total = np.zeros(2, int), 0
    fmt = lambda v: f"{v[0]:.1f} [{v[1]:.1f}, {v[2]:.1f}]"
    for env in common:
        a, b = (report.load_env(os.path.join(r, env)) for r in (args.first, args.second))
        for method in [m for m in a["returns"] if m in b["returns"]]:
            (pa, sa), (pb, sb) = intervals(a["returns"][method]), intervals(b["returns"][method])
            ok = [not (x[2] < y[1] or y[2] < x[1]) for x, y in ((pa, pb), (sa, sb))]
            overlaps += ok
            total += 1
            flags = ["yes" if o else "**no**" for o in ok]
            print(f"| {env} | {method} | {fmt(pa)} | {fmt(pb)} | {flags[0]} | {fmt(sa)} | {fmt(sb)} | {flags[1]} |")
    print(f"\nreplicate CIs that overlap: paper's {overlaps[0]}/{total}, seed-level {overlaps[1]}/{total}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
