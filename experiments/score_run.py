"""Scores a `python -m jcpl_jax.train` run folder against the references of a reproduce env folder:
normalised and raw-return IQMs, each with the paper's and the seed-level CI (whole agents
resampled, as a grid's summary.json has them: `report.iqm_measures`, with that grid's threshold
for degenerate contexts), and the last training
window's Q estimate, temperature and return (median over seeds). Runs that went non-finite in
training (its summary.json's `nonfinite`, `--nonfinite record`) are named and left out.

    python experiments/score_run.py results/cpu-ablation/cartpole-jcpl-policy --references results/paper/cartpole
"""

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from jcpl_jax.measures import metrics, nonfinite, references, report  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", help="a run folder with scores.npz and curves.npz")
    p.add_argument("--references", required=True, help="an env folder of python -m jcpl_jax.reproduce (references/)")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap replicates per interval")
    args = p.parse_args()
    try:
        scores, curves = (np.load(os.path.join(args.run_dir, f)) for f in ("scores.npz", "curves.npz"))
        env, contexts, interp = str(scores["env"]), scores["contexts"], scores["interpolation"].astype(bool)
        mass = references.ant_mass(scores)
        rand = references.load(args.references, env, "random", contexts, mass_mode=mass)
        default = references.load(args.references, env, "default", contexts, int(scores["train_steps"]), mass)
    except (OSError, KeyError, ValueError) as err:
        sys.exit(f"score_run.py: {err}")
    subsets = metrics.subset_masks(interp)
    dropped = nonfinite.left_out(args.run_dir)
    keep = nonfinite.kept_rows(scores["methods"], scores["seeds"], dropped)
    labels = scores["methods"].astype(str)
    print(f"{env}: {args.run_dir}, references from {args.references}\n")
    for label, seeds in dropped.items():
        print(f"{label}: seeds {', '.join(map(str, seeds))} went non-finite in training and are left out\n")
    print("| method | IQM [95% CI] | " + " | ".join(subsets) + " |\n| --- | --- | --- | --- | --- |")
    returns = {label: scores["returns"][(labels == label) & keep] for label in dict.fromkeys(labels[keep])}
    grid_summary = os.path.join(args.references, "summary.json")  # its degenerate-context threshold, if measured
    fraction = (json.load(open(grid_summary)).get("normalisation", {}) if os.path.exists(grid_summary) else {}).get(
        "min_span_fraction", metrics.MIN_SPAN_FRACTION)
    measures = report.iqm_measures(returns, rand, default, subsets, reps=args.reps, min_span_fraction=fraction)
    rows = {"iqm": "normalised, paper CI", "iqm_seed": "normalised, seed-level CI",
            "iqm_raw": "raw return, paper CI", "iqm_raw_seed": "raw return, seed-level CI"}
    for label in returns:
        for key, name in rows.items():
            iqm = measures[key][label]
            print(f"| {label} | {name} | " + " | ".join(metrics.format_interval(iqm.get(s)) for s in subsets) + " |")
    print("\nlast training window, median over seeds:")
    run_labels = curves["methods"].astype(str)
    kept = nonfinite.kept_rows(run_labels, curves["seeds"], dropped)
    for label in dict.fromkeys(run_labels[kept]):
        rows = (run_labels == label) & kept
        last = lambda name: float(np.nanmedian(curves[name][rows, -1]))
        ret = float(np.nanmedian(curves["episode_return"][rows, -3:]))
        print(f"  {label}: Q estimate {last('q'):.1f}, alpha {last('alpha'):.3g}, training return {ret:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
