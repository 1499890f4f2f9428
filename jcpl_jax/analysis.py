"""What the learned encoders encode (Table 4): how well a random forest recovers the context
value from the latent, by mean squared error, per seed. Two protocols (`--latent-protocol`):

- `episode-end` (ours, the default): the latent each agent held at the end of each evaluation
  episode, [seeds, contexts, episodes, latent]; 5-fold cross-validation (the paper's text).
- `authors` (the authors' script): 20 per-step latents from one episode per context, the initial
  zero latent included, [seeds, contexts, 20, latent]; the mean MSE over 5 random 80/20 splits.

The target is the eval context value, raw (in the feature's unit), so MSEs of different envs are on
different scales. The authors' script lists CartPole's tau values as Pendulum's eval contexts;
`targets` lets a caller reproduce that (`experiments/table4_latent_mse.py --pendulum-targets cartpole`).
"""

from __future__ import annotations

import numpy as np

LATENT_PROTOCOLS = ("episode-end", "authors")


def _forest(seed: int, n_estimators: int):
    """One thread: with several, sklearn sums the trees' predictions in the order the threads finish
    (an MSE that changes in its last bits between runs), and on forests of a few hundred rows the
    threads cost more than they save (0.097 s a fit on one thread, 0.134 s on two, 2-core CPU)."""
    from sklearn.ensemble import RandomForestRegressor

    return RandomForestRegressor(n_estimators=n_estimators, random_state=seed, n_jobs=1)


def _mse(x, y, cv, seed: int, n_estimators: int) -> float:
    """Mean test MSE of one seed's forest over the splits of `cv`."""
    from sklearn.model_selection import cross_val_score

    return -np.mean(cross_val_score(_forest(seed, n_estimators), x, y, cv=cv, scoring="neg_mean_squared_error"))


def _mse_per_seed(xs, ys, make_cv, seed: int, n_estimators: int, jobs: int = 1) -> np.ndarray:
    """[seeds] mean test MSE of a random forest per seed: features xs[s], targets ys[s], splits make_cv(seed').

    jobs > 1 fits the seeds' forests in that many processes: the same numbers, since each
    forest is one thread with its own random_state. At 100 seeds an env's 1000 forest fits
    (2 methods x 5 folds) were ~230 s of the 280 s its measures took on one process of the 2-core
    CPU (2026-12-15; mostly sklearn's per-tree Python overhead on 200-row forests)."""
    args = [(x, y, make_cv(seed + s), seed + s, n_estimators) for s, (x, y) in enumerate(zip(xs, ys))]
    if jobs > 1 and len(args) > 1:
        import concurrent.futures
        import multiprocessing

        # spawn: the caller may hold JAX's threads, which a fork would copy mid-state. A pool of its
        # own, shut down here: joblib's reusable one outlives the call, and a measures worker that
        # used it waited out its 300 s idle timeout before it could exit.
        with concurrent.futures.ProcessPoolExecutor(min(jobs, len(args)),
                                                    mp_context=multiprocessing.get_context("spawn")) as pool:
            return np.array(list(pool.map(_mse, *zip(*args))))
    return np.array([_mse(*a) for a in args])


def latent_mse(latents: np.ndarray, contexts: np.ndarray, folds: int = 5, seed: int = 0,
               n_estimators: int = 100, jobs: int = 1) -> np.ndarray:
    """[seeds] cross-validated MSE of RandomForestRegressor(latent) -> context, one per seed
    (`episode-end`: latents [seeds, contexts, episodes, latent])."""
    from sklearn.model_selection import KFold

    latents = np.asarray(latents, np.float64)
    seeds, num_contexts, episodes, size = latents.shape
    y = np.repeat(np.asarray(contexts, np.float64), episodes)
    xs = [latents[s].reshape(num_contexts * episodes, size) for s in range(seeds)]
    return _mse_per_seed(xs, [y] * seeds, lambda r: KFold(n_splits=folds, shuffle=True, random_state=r),
                         seed, n_estimators, jobs)


def latent_mse_authors(latent_steps: np.ndarray, contexts: np.ndarray, splits: int = 5, test_size: float = 0.2,
                       seed: int = 0, n_estimators: int = 100, jobs: int = 1) -> np.ndarray:
    """[seeds] the authors' protocol: per seed, the per-step latents [contexts, steps, latent] of one
    episode per context (NaN rows, after an episode ended, dropped) against the context value, mean
    test MSE over `splits` random splits of `test_size`."""
    from sklearn.model_selection import ShuffleSplit

    latent_steps = np.asarray(latent_steps, np.float64)
    seeds, num_contexts, steps, size = latent_steps.shape
    y = np.repeat(np.asarray(contexts, np.float64), steps)
    xs = [latent_steps[s].reshape(num_contexts * steps, size) for s in range(seeds)]
    keep = [np.all(np.isfinite(x), 1) for x in xs]
    return _mse_per_seed([x[k] for x, k in zip(xs, keep)], [y[k] for k in keep],
                         lambda r: ShuffleSplit(n_splits=splits, test_size=test_size, random_state=r),
                         seed, n_estimators, jobs)
