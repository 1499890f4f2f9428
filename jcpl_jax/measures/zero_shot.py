"""The zero-shot result of one run folder, as `train` and `evaluate` print it when they end.

A run folder has no references (the random and default agents `reproduce` trains), so the table
is of raw returns: per method, the IQM of zero-shot returns on C_eval (every seed's every episode
at every eval context) with its 95% stratified-bootstrap CI (the paper's protocol: seeds x
episodes redrawn within each context), on the interpolation subset (eval contexts inside
C_train's range), the extrapolation subset and all of C_eval.
"""

from __future__ import annotations

import os

import numpy as np

from jcpl_jax import files
from jcpl_jax.measures import metrics

SUBSETS = ("interpolation", "extrapolation", "all")


def intervals(returns: np.ndarray, labels, interpolation, reps: int = 2000) -> dict:
    """label -> subset -> (IQM, low, high) of raw returns [runs, contexts, episodes]; `labels` [runs]."""
    labels = np.asarray(labels)
    by_label = {str(l): metrics.score_matrix(returns[labels == l]) for l in dict.fromkeys(labels.tolist())}
    return metrics.iqm_intervals(by_label, metrics.subset_masks(interpolation), reps=reps)


def table(run_dir: str, reps: int = 2000) -> str:
    """The lines `train` and `evaluate` end with: what the numbers are, one row per method, and
    where the files are."""
    d = np.load(os.path.join(run_dir, "scores.npz"))
    path = os.path.join(run_dir, "summary.json")  # a random reference's folder has none
    summary = files.read_json(path) if os.path.exists(path) else {}
    bad = {(r["method"], r["seed"]) for r in summary.get("nonfinite", [])}  # left out, as every measure does
    keep = np.array([(str(l), int(s)) not in bad for l, s in zip(d["methods"], d["seeds"])])  # one entry per run
    returns, labels = d["returns"][keep], d["methods"][keep]
    seeds = len(set(d["seeds"][keep].tolist()))
    found = intervals(returns, labels, d["interpolation"], reps)
    width = max(len("method"), *(len(l) for l in found))
    head = f"{'method':<{width}}  " + "  ".join(f"{s:<26}" for s in SUBSETS)
    rows = [f"{label:<{width}}  " + "  ".join(f"{_cell(by.get(s)):<26}" for s in SUBSETS) for label, by in found.items()]
    interp = np.asarray(d["interpolation"], bool)
    lines = [f"zero-shot return on C_eval ({d['env']}: {interp.sum()} interpolation + {(~interp).sum()} extrapolation "
             f"contexts, {seeds} seed(s) x {int(d['episodes'])} episode(s) each): IQM [95% CI over seeds x episodes]",
             head.rstrip(), *(r.rstrip() for r in rows), f"files: {run_dir} (scores.npz: every return{'; summary.json; curves.npz' if summary else ''})"]
    if seeds < 5:
        lines.insert(-1, f"(with {seeds} seed(s) the CI shows episode noise more than the spread between trained agents)")
    return "\n".join(lines)


def _cell(v) -> str:
    return "-" if v is None else f"{v[0]:.1f} [{v[1]:.1f}, {v[2]:.1f}]"


def summary_line(run_dir: str) -> str:
    """The training-curve number `train` prints beside the table, named as what it is."""
    summary = files.read_json(os.path.join(run_dir, "summary.json"))
    final, seeds = summary.get("final_return_mean"), len(summary["seeds"]) - len(summary.get("nonfinite", []))
    if final is None:
        return f"training return: n/a (no training episode ended in the last 10% of training, over {seeds} seed(s))"
    return (f"training return: {final:.2f} (mean return of the training episodes that ended in the last 10% of "
            f"training, over {seeds} seed(s); not the zero-shot score)")
