"""Divergence flags: a run whose Q estimates leave what the env's rewards allow.

Every env declares `max_abs_reward` R, a bound on |r| per step. With discount gamma every
discounted return, and so every true Q, lies within R / (1 - gamma). SAC's soft Q also adds the
entropy bonus -alpha log pi at every step, whose mean is at most alpha H_max, H_max = |A| log(2 s)
the entropy of the uniform law on the action box [-s, s]^|A| (s = the env's `action_scale`, the
units log pi is in). So at an update whose temperature is alpha the critic's Q is held to

    |Q| <= B(alpha) = (R + alpha max(H_max, 0)) / (1 - gamma).

The episode-length bound T R is not used: SAC bootstraps through time-limit truncation, so Q
estimates an infinite-horizon value that may exceed it (and with T >= 1 / (1 - gamma), as in every
env here, it would not be tighter). A run is *diverged* from the first learning iteration whose
batch-mean Q (the `q` metric, mean over the twin critics and the batch) breaks its bound; the
flag is a diagnosis, not a stop, unless the driver is asked to stop (`--stop-on-divergence`).
"""

from __future__ import annotations

import math

import numpy as np


def max_entropy(env) -> float:
    """H_max: entropy of the uniform law on the env's action box, in the units of log pi (nats)."""
    return max(env.action_size * math.log(2.0 * env.action_scale), 0.0)


def q_bound(env, gamma: float, alpha) -> np.ndarray:
    """B(alpha): the largest |Q| the env's rewards and the entropy bonus allow (broadcasts over alpha)."""
    return (env.max_abs_reward + np.asarray(alpha, np.float64) * max_entropy(env)) / (1.0 - gamma)


def first_divergence(q: np.ndarray, alpha: np.ndarray, learning: np.ndarray, env, gamma: float) -> np.ndarray:
    """[R] index of the first iteration whose |q| exceeds its bound (learning iterations only), -1 if none.

    q, alpha: [R, T] per-iteration batch-mean Q and temperature; learning: [T] bool.
    """
    q, alpha = np.asarray(q, np.float64), np.asarray(alpha, np.float64)
    with np.errstate(invalid="ignore"):
        broken = (np.abs(q) > q_bound(env, gamma, alpha)) & np.asarray(learning, bool)[None]
    return np.where(broken.any(1), np.argmax(broken, 1), -1)


def describe(diverged_at: np.ndarray, labels, seeds) -> list[dict]:
    """[{method, seed, env_step}] of the diverged runs; `diverged_at`: [R] env step, -1 for none."""
    return [{"method": str(labels[i]), "seed": int(seeds[i]), "env_step": int(s)}
            for i, s in enumerate(np.asarray(diverged_at)) if s >= 0]
