"""Divergence flags: a run whose Q estimates leave what the env's rewards allow.

Every env declares `reward_range` (r_min, r_max), bounds on the reward per step. With discount
gamma a discounted return (an episode that terminates adds zeros) lies in
[min(r_min, 0), max(r_max, 0)] / (1 - gamma). SAC's soft Q also adds the entropy bonus
-alpha log pi at every step, whose mean is at most alpha H_max, H_max = |A| log(2 s) the entropy
of the uniform law on the action box [-s, s]^|A| (s = the env's `action_scale`, the units log pi is
in). So at an update whose temperature is alpha the critic's Q is held above by

    U(alpha) = (max(r_max, 0) + alpha max(H_max, 0)) / (1 - gamma),

which is one-sided: Pendulum's rewards are never positive, so a Pendulum Q above alpha H_max /
(1 - gamma) is overestimation however small it looks against the rewards' scale. The bonus has no
lower bound (a narrow tanh-Gaussian's log pi grows without limit near the box's edges), so below
Q is held by the same margin mirrored, L(alpha) = -(R + alpha max(H_max, 0)) / (1 - gamma) with
R = max(|r_min|, |r_max|): a heuristic on that side, loose so that a confident policy's negative
bonus has room.

The episode-length bound T R is not used: SAC bootstraps through time-limit truncation, so Q
estimates an infinite-horizon value that may exceed it (and with T >= 1 / (1 - gamma), as in every
env here, it would not be tighter). A run is *diverged* from the first learning iteration whose
batch-mean Q (the `q` metric, mean over the twin critics and the batch) leaves [L, U]; the
flag is a diagnosis, not a stop, unless the driver is asked to stop (`--stop-on-divergence`).
"""

from __future__ import annotations

import math

import numpy as np


def max_entropy(env) -> float:
    """H_max: entropy of the uniform law on the env's action box, in the units of log pi (nats)."""
    return max(env.action_size * math.log(2.0 * env.action_scale), 0.0)


def q_bounds(env, gamma: float, alpha) -> tuple[np.ndarray, np.ndarray]:
    """(L(alpha), U(alpha)): the Q estimates the env's rewards and the entropy bonus allow (broadcast over alpha)."""
    r_min, r_max = env.reward_range
    bonus = np.asarray(alpha, np.float64) * max_entropy(env)
    return (-(max(abs(r_min), abs(r_max)) + bonus) / (1.0 - gamma), (max(r_max, 0.0) + bonus) / (1.0 - gamma))


def first_divergence(q: np.ndarray, alpha: np.ndarray, learning: np.ndarray, env, gamma: float) -> np.ndarray:
    """[R] index of the first iteration whose q leaves its bounds (learning iterations only), -1 if none.

    q, alpha: [R, T] per-iteration batch-mean Q and temperature; learning: [T] bool.
    """
    q, alpha = np.asarray(q, np.float64), np.asarray(alpha, np.float64)
    with np.errstate(invalid="ignore"):
        lower, upper = q_bounds(env, gamma, alpha)
        broken = ((q < lower) | (q > upper)) & np.asarray(learning, bool)[None]
    return np.where(broken.any(1), np.argmax(broken, 1), -1)


def describe(diverged_at: np.ndarray, labels, seeds) -> list[dict]:
    """[{method, seed, env_step}] of the diverged runs; `diverged_at`: [R] env step, -1 for none."""
    return [{"method": str(labels[i]), "seed": int(seeds[i]), "env_step": int(s)}
            for i, s in enumerate(np.asarray(diverged_at)) if s >= 0]
