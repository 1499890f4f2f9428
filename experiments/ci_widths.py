"""How much do more seeds narrow the CIs, and do the verdicts change? From one results root with many
seeds per method (e.g. `reproduce --seeds 100`), each measure is recomputed on the first k seeds of
every method, the default reference's included (so k = 10 is what a 10-seed grid of the same sweep
would have reported): per env and method the seed-level IQM of normalised scores, then of raw
returns (MountainCar's normalised scale moves with its default reference's seeds: RESULTS.md), over
all eval contexts with its 95% CI (whole agents resampled) and the CI's width at each k; then each of the
paper's claims with its verdict at each k (`claims.env_claims` on the first k agents of each method: the
CI of the difference decides; the references stay whole there).

    python experiments/ci_widths.py results/seeds100 --seeds 10 100
"""

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from jcpl_jax import envs, files  # noqa: E402
from jcpl_jax.measures import claims, metrics, references, report  # noqa: E402


def first_seeds(env_dir: str, k: int, reps: int) -> dict:
    """The measures of `paper.claims` (`report.iqm_measures` over all eval contexts, latent_mse) on
    each method's first k seeds, normalised by the random reference and the default reference's first k seeds."""
    d = report.load_env(env_dir)
    have = min(r.shape[0] for r in d["returns"].values())
    if k > have:
        raise ValueError(f"{env_dir} has {have} seeds per method, fewer than {k}")
    with np.load(references.path(env_dir, "default")) as f:
        default = metrics.reference_mean(f["returns"][:k])
    rand = references.load(env_dir, d["env"], "random", d["contexts"], mass_mode=d["ant_mass"])
    old = files.read_json(os.path.join(env_dir, "summary.json"))
    returns = {l: r[:k] for l, r in d["returns"].items()}
    every = {"all": np.ones(len(d["contexts"]), bool)}
    return {**report.iqm_measures(returns, rand, default, every, reps, old["normalisation"]["min_span_fraction"]),
            "latent_mse": {l: {"per_seed": m["per_seed"][:k]} for l, m in old["latent_mse"].items()}}


def width_table(at: dict, done: list[str], ks: list[int], key: str, what: str) -> None:
    """One markdown table: per env and method the seed-level IQM of `key` (a `report.iqm_measures`
    measure) over all eval contexts at each k, with its CI's width and the first k's width over the last's."""
    print(f"Seed-level IQM of {what}, all eval contexts [95% CI, whole agents resampled] (width)\n")
    print("| env | method | " + " | ".join(f"{k} seeds" for k in ks) + f" | width {ks[0]} / width {ks[-1]} |")
    print("| --- | --- |" + " --- |" * len(ks) + " ---: |")
    for env in done:
        for m in at[ks[0]][env][key]:
            cis = [at[k][env][key][m].get("all") for k in ks]
            if any(c is None for c in cis):
                continue  # every context degenerate
            widths = [c[2] - c[1] for c in cis]
            ratio = f"{widths[0] / widths[-1]:.2f}" if widths[-1] > 0 else "-"
            cells = " | ".join(f"{metrics.format_interval(c)} ({w:.3f})" for c, w in zip(cis, widths))
            print(f"| {env} | {m} | {cells} | {ratio} |")
    print()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", help="a results root written by python -m jcpl_jax.reproduce")
    p.add_argument("--seeds", type=int, nargs="+", default=[10, 100], help="numbers of first seeds to compare")
    p.add_argument("--bootstrap-reps", type=int, default=2000)
    args = p.parse_args(argv)
    if any(k < 1 for k in args.seeds):
        sys.exit(f"--seeds must be positive, got {args.seeds}")
    done = [e for e in envs.REGISTRY if os.path.exists(os.path.join(args.root, e, "summary.json"))]
    if not done:
        sys.exit(f"no finished env under {args.root}: make it with python -m jcpl_jax.reproduce --out {args.root}")
    try:
        at = {k: {e: first_seeds(os.path.join(args.root, e), k, args.bootstrap_reps) for e in done} for k in args.seeds}
    except ValueError as e:
        sys.exit(str(e))
    ks = args.seeds
    for key, what in (("iqm_seed", "normalised scores"), ("iqm_raw_seed", "raw returns")):
        width_table(at, done, ks, key, what)
    print(f"(Independent seeds narrow a CI by sqrt(k1 / k2): {np.sqrt(ks[-1] / ks[0]):.2f} from {ks[0]} to {ks[-1]}.)\n")
    verdicts = {k: [r for e in done for r in claims.env_claims(e, os.path.join(args.root, e), reps=args.bootstrap_reps,
                                                                 first=k)] for k in ks}
    print("| claim | " + " | ".join(f"verdict at {k} seeds (difference [95% CI])" for k in ks) + " |")
    print("| --- |" + " --- |" * len(ks))
    for i, row in enumerate(verdicts[ks[0]]):
        cells = [f"{verdicts[k][i]['verdict']} ({metrics.format_interval(verdicts[k][i]['difference'])})" for k in ks]
        print(f"| {row['claim']} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
