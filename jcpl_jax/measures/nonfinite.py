"""Runs whose training went NaN/Inf, and how a sweep and its measures deal with them.

A sweep's runs are vmapped and never mix, so one run's NaN leaves the others' numbers untouched.
`run_sweep` either stops at the first non-finite value (`stop`, the `train` command's default:
a lone run has nothing to go on with) or records it and trains on (`record`, the grid's default:
one bad seed must not end a grid that a rerun would only resume into the same NaN). A recorded run
is named, with the env step by which it went bad, in train/summary.json (`nonfinite`), and every
measure leaves it out by name (`kept_rows`); the tables say how many seeds each method lost.

A run counts as non-finite from the first iteration (warm-up included) whose losses, Q, alpha or
episode returns hold a NaN/Inf (`first_nonfinite`: the records alone decide, so a sweep resumed from a
checkpoint finds the same step), or at the end of its budget if only its final parameters do.
"""

from __future__ import annotations

import os

import numpy as np


from jcpl_jax import files

MODES = ("stop", "record")


def bad_quantities(params_ok: dict, chunk, n: int) -> dict[int, list[str]]:
    """run -> the quantities that went NaN/Inf in a chunk's first `n` iterations or in the parameters.

    params_ok: network name -> [runs] bool, every parameter finite (on the host); chunk: the chunk's
    `IterationMetrics` on the host, [runs, iterations, ...]."""
    bad: dict[int, list[str]] = {}
    for name, value in chunk.update._asdict().items():
        for run in np.flatnonzero(~_finite_rows(np.asarray(value)[:, :n])):
            bad.setdefault(int(run), []).append(name)
    for run in np.flatnonzero(~_finite_rows(np.asarray(chunk.episode_return)[:, :n])):
        bad.setdefault(int(run), []).append("episode_return")
    for name, ok in params_ok.items():
        for run in np.flatnonzero(~np.asarray(ok)):
            bad.setdefault(int(run), []).append(f"{name} parameters")
    return bad


def _finite_rows(x: np.ndarray) -> np.ndarray:
    """[runs] whether every value of each run's row is finite."""
    return np.all(np.isfinite(x.reshape(x.shape[0], -1)), 1)


def first_nonfinite(records, upto: int, num_envs: int) -> np.ndarray:
    """[runs] env step by which each run's records first held a NaN/Inf in iterations [0, upto), -1 if never.

    records: `IterationMetrics` on the host, [runs, iterations, ...]."""
    def bad_iterations(x):  # [runs, upto]
        x = np.asarray(x)[:, :upto]
        return ~np.all(np.isfinite(x.reshape(x.shape[0], x.shape[1], -1)), 2)
    bad = bad_iterations(records.episode_return)
    for value in records.update._asdict().values():
        bad |= bad_iterations(value)
    return np.where(bad.any(1), (bad.argmax(1) + 1) * num_envs, -1)


def left_out(run_dir: str) -> dict[str, list[int]]:
    """label -> seeds of the runs a run folder's train summary names as non-finite ({} if none, or
    for a folder written before runs were recorded)."""
    path = os.path.join(run_dir, "summary.json")
    runs = files.read_json(path).get("nonfinite", []) if os.path.exists(path) else []
    out: dict[str, list[int]] = {}
    for r in runs:
        out.setdefault(r["method"], []).append(int(r["seed"]))
    return {l: sorted(s) for l, s in out.items()}


def kept_rows(labels, seeds, dropped: dict[str, list[int]]) -> np.ndarray:
    """[rows] True for each (label, seed) row that is not among `dropped` (`left_out`)."""
    return np.array([int(s) not in dropped.get(str(l), ()) for l, s in zip(labels, seeds)], bool)
