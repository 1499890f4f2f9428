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

import concurrent.futures
import contextlib
import multiprocessing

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


@contextlib.contextmanager
def process_pool(jobs: int):
    """`jobs` > 1: a pool of that many processes, shut down on leaving, its queued work cancelled
    on an error; else None (the caller works in its own process). Spawn: the caller may hold JAX's
    threads, which a fork would copy mid-state. A pool of the caller's, not joblib's reusable one,
    which outlives the call: a measures worker that used it waited out its 300 s idle timeout
    before it could exit."""
    if jobs <= 1:
        yield None
        return
    pool = concurrent.futures.ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"))
    try:
        yield pool
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


def _fit(tasks: list[tuple], jobs: int = 1, pool=None) -> np.ndarray:
    """[tasks] mean test MSE of one random forest per task (`_mse`'s arguments).

    jobs > 1 fits them in that many processes: the same numbers, since each forest is one thread
    with its own random_state. At 100 seeds an env's 1000 forest fits (2 methods x 5 folds) were
    ~230 s of the 280 s its measures took on one process of the 2-core CPU (mostly sklearn's
    per-tree Python overhead on 200-row forests). Every label's seeds go to one pool
    (`latent_mse_by_label`): a pool per label spawned its processes again each time, and 10 seeds
    left cores idle on a 16-core host. `pool`: a `process_pool` of the caller's to fit them in
    instead (`report.env_report` shares one with the bootstraps and figures)."""
    if pool is None and jobs > 1 and len(tasks) > 1:
        with process_pool(min(jobs, len(tasks))) as own:
            return _fit(tasks, pool=own)
    if pool is not None and tasks:
        return np.array(list(pool.map(_mse, *zip(*tasks))))
    return np.array([_mse(*t) for t in tasks])


def _seed_tasks(xs, ys, make_cv, seed: int, n_estimators: int) -> list[tuple]:
    """One forest task per seed: features xs[s], targets ys[s], splits make_cv(seed + s)."""
    return [(x, y, make_cv(seed + s), seed + s, n_estimators) for s, (x, y) in enumerate(zip(xs, ys))]


def _episode_end_tasks(latents: np.ndarray, contexts: np.ndarray, folds: int = 5, seed: int = 0,
                       n_estimators: int = 100) -> list[tuple]:
    from sklearn.model_selection import KFold

    latents = np.asarray(latents, np.float64)
    seeds, num_contexts, episodes, size = latents.shape
    y = np.repeat(np.asarray(contexts, np.float64), episodes, axis=0)  # (C x episodes,) or (C x episodes, d)
    xs = [latents[s].reshape(num_contexts * episodes, size) for s in range(seeds)]
    folds = min(folds, num_contexts * episodes)  # a tiny grid (fewer latents than folds): leave-one-out
    return _seed_tasks(xs, [y] * seeds, lambda r: KFold(n_splits=folds, shuffle=True, random_state=r),
                       seed, n_estimators)


def _authors_tasks(latent_steps: np.ndarray, contexts: np.ndarray, splits: int = 5, test_size: float = 0.2,
                   seed: int = 0, n_estimators: int = 100) -> list[tuple]:
    from sklearn.model_selection import ShuffleSplit

    latent_steps = np.asarray(latent_steps, np.float64)
    seeds, num_contexts, steps, size = latent_steps.shape
    y = np.repeat(np.asarray(contexts, np.float64), steps, axis=0)
    xs = [latent_steps[s].reshape(num_contexts * steps, size) for s in range(seeds)]
    keep = [np.all(np.isfinite(x), 1) for x in xs]
    return _seed_tasks([x[k] for x, k in zip(xs, keep)], [y[k] for k in keep],
                       lambda r: ShuffleSplit(n_splits=splits, test_size=test_size, random_state=r),
                       seed, n_estimators)


def latent_mse(latents: np.ndarray, contexts: np.ndarray, folds: int = 5, seed: int = 0,
               n_estimators: int = 100, jobs: int = 1) -> np.ndarray:
    """[seeds] cross-validated MSE of RandomForestRegressor(latent) -> context, one per seed
    (`episode-end`: latents [seeds, contexts, episodes, latent])."""
    return _fit(_episode_end_tasks(latents, contexts, folds, seed, n_estimators), jobs)


def latent_mse_authors(latent_steps: np.ndarray, contexts: np.ndarray, splits: int = 5, test_size: float = 0.2,
                       seed: int = 0, n_estimators: int = 100, jobs: int = 1) -> np.ndarray:
    """[seeds] the authors' protocol: per seed, the per-step latents [contexts, steps, latent] of one
    episode per context (NaN rows, after an episode ended, dropped) against the context value, mean
    test MSE over `splits` random splits of `test_size`."""
    return _fit(_authors_tasks(latent_steps, contexts, splits, test_size, seed, n_estimators), jobs)


def latent_mse_by_label(latents: dict[str, np.ndarray], contexts: np.ndarray, protocol: str = "episode-end",
                        jobs: int = 1, pool=None) -> dict[str, np.ndarray]:
    """label -> [seeds] MSE under `protocol` (`latent_mse` or `latent_mse_authors` of each label's
    latents, to the bit), every label's forests fitted in one pool of `jobs` processes (or `pool`)."""
    if protocol not in LATENT_PROTOCOLS:
        raise ValueError(f"unknown latent protocol {protocol!r}; valid: {', '.join(LATENT_PROTOCOLS)}")
    make = _episode_end_tasks if protocol == "episode-end" else _authors_tasks
    tasks = {label: make(z, contexts) for label, z in latents.items()}
    mses = _fit([t for ts in tasks.values() for t in ts], jobs, pool)
    bounds = np.cumsum([0] + [len(ts) for ts in tasks.values()])
    return {label: mses[a:b] for label, a, b in zip(tasks, bounds[:-1], bounds[1:])}
