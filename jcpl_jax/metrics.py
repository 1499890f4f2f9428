"""The paper's measures: learning curves and their area (Table 1).

Training metrics arrive per iteration, shaped [runs, iterations, ...]; iteration t ends at env
step (t + 1) * N. Curves average them over windows of `log_every` env steps.
"""

from __future__ import annotations

import numpy as np

LOSS_CURVES = ("critic_loss", "q", "predictor_loss", "alpha")
ACTOR_CURVES = ("actor_loss", "alpha_loss", "entropy")  # only iterations with actor steps count


def _window_mean(values: np.ndarray, weights: np.ndarray, window: np.ndarray, num_windows: int) -> np.ndarray:
    """values, weights: [R, T]; window: [T] -> weighted mean per window [R, W], NaN where empty."""
    runs = values.shape[0]
    total = np.zeros((runs, num_windows))
    count = np.zeros((runs, num_windows))
    np.add.at(total, (slice(None), window), values * weights)
    np.add.at(count, (slice(None), window), weights)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1e-12), np.nan)


def learning_curves(metrics, num_envs: int, warmup_iters: int, log_every: int) -> dict[str, np.ndarray]:
    """Windowed curves from per-iteration metrics.

    Returns `step` [W] (env steps at each window's end), `episode_return` [R, W] (mean return of
    the episodes that ended in the window, NaN if none did), `episodes` [R, W], and one [R, W]
    curve per loss (learning iterations only).
    """
    done = np.asarray(metrics.episode_done, np.float64)  # [R, T, N]
    runs, iters = done.shape[:2]
    end_step = (np.arange(iters) + 1) * num_envs
    window = (end_step - 1) // log_every
    num_windows = int(window[-1]) + 1
    step = np.minimum((np.arange(num_windows) + 1) * log_every, iters * num_envs)
    ret_sum = np.sum(np.asarray(metrics.episode_return) * done, -1)
    ep_count = np.sum(done, -1)
    curves = {
        "step": step,
        "episode_return": _window_mean(ret_sum / np.maximum(ep_count, 1), ep_count, window, num_windows),
        "episodes": np.stack([np.bincount(window, weights=c, minlength=num_windows) for c in ep_count]),
    }
    learning = np.broadcast_to((np.arange(iters) >= warmup_iters).astype(np.float64), (runs, iters))
    for name in LOSS_CURVES:
        curves[name] = _window_mean(np.asarray(getattr(metrics.update, name), np.float64), learning,
                                    window, num_windows)
    has_actor = (np.asarray(metrics.update.actor_steps) > 0).astype(np.float64)
    for name in ACTOR_CURVES:
        curves[name] = _window_mean(np.asarray(getattr(metrics.update, name), np.float64), has_actor,
                                    window, num_windows)
    return curves


def final_return(metrics, fraction: float = 0.1) -> np.ndarray:
    """[R] mean return of the episodes that ended in the last `fraction` of each run."""
    done = np.asarray(metrics.episode_done, np.float64)
    start = int(done.shape[1] * (1 - fraction))
    ret = np.asarray(metrics.episode_return)[:, start:]
    d = done[:, start:]
    n = d.sum((1, 2))
    with np.errstate(invalid="ignore"):
        return np.where(n > 0, (ret * d).sum((1, 2)) / np.maximum(n, 1), np.nan)


def auc(step: np.ndarray, episode_return: np.ndarray) -> np.ndarray:
    """[R] area under each run's learning curve, in return x thousand env steps.

    The paper does not define its AUC (Table 1); this is the trapezoidal area under the mean
    episodic return over training env steps, using the windows in which episodes ended.
    Compare methods by it, not the paper's magnitudes.
    """
    out = np.full(episode_return.shape[0], np.nan)
    x = np.asarray(step, np.float64) / 1000.0
    for r, y in enumerate(np.asarray(episode_return, np.float64)):
        ok = np.isfinite(y)
        if ok.sum() >= 2:
            out[r] = np.trapezoid(y[ok], x[ok])
    return out
