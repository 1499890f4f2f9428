"""The paper's measures: normalised scores, IQM with stratified-bootstrap CIs and performance
profiles (rliable's numbers, computed here vectorised), learning curves and their area (Table 1).

Zero-shot scores arrive as returns [seeds, contexts, episodes]. For rliable a method's scores are
a matrix [N, C]: N = seeds x episodes "runs" (200 in the paper) per task, the tasks being eval
contexts. The stratified bootstrap resamples runs within each context.

The paper's N = 200 treats the 20 episodes of one trained agent as independent runs. They are not:
they share the agent, so that CI measures the episodes' noise, not the seeds'. `seed_matrix`
gives the seed-level alternative, [seeds, C] of per-seed mean scores, and its bootstrap
(`resample="agents"`) draws whole trained agents (N = 10), each with its scores on every context:
one agent is scored on all contexts, so its scores correlate across them, and rliable's
stratified bootstrap, which redraws every context's runs independently, averages that correlation
away: too narrow where agents differ across the board. (RESULTS.md, "Replicates": the grid rerun
on another GPU model had its seed-level raw-return IQM inside 14 of 20 stratified CIs and 15 of 20
agent-level ones, where calibrated CIs would hold ~17: both optimistic at 10 seeds.)

Training metrics arrive per iteration, shaped [runs, iterations, ...]; iteration t ends at env
step (t + 1) * N. Curves average them over windows of `log_every` env steps.
"""

from __future__ import annotations

import numpy as np

SUBSETS = ("interpolation", "extrapolation", "all")


def finite_mean(x) -> float:
    """Mean of the finite values of `x` (NaN if there are none)."""
    x = np.asarray(x, np.float64)
    return float(np.mean(x[np.isfinite(x)])) if np.isfinite(x).any() else float("nan")


def subset_masks(interpolation: np.ndarray) -> dict[str, np.ndarray]:
    """[C] bool interpolation mask -> the masks of SUBSETS (interpolation, extrapolation, all)."""
    interp = np.asarray(interpolation, bool)
    return {"interpolation": interp, "extrapolation": ~interp, "all": np.ones_like(interp)}


def format_interval(v, missing: str = "") -> str:
    """(point, low, high) -> "point [low, high]" at 3 decimals; `missing` where v is None."""
    return missing if v is None else f"{v[0]:.3f} [{v[1]:.3f}, {v[2]:.3f}]"


def score_matrix(returns: np.ndarray) -> np.ndarray:
    """[seeds, contexts, episodes] -> [seeds * episodes, contexts] (rliable's runs x tasks)."""
    r = np.asarray(returns, np.float64)
    return np.transpose(r, (0, 2, 1)).reshape(-1, r.shape[1])


def seed_matrix(returns: np.ndarray) -> np.ndarray:
    """[seeds, contexts, episodes] -> [seeds, contexts]: each trained agent's mean over episodes."""
    return np.asarray(returns, np.float64).mean(2)


def reference_mean(returns: np.ndarray) -> np.ndarray:
    """[C] mean return per eval context of a reference (random or default) agent."""
    return np.asarray(returns, np.float64).mean((0, 2))


def reference_iqm(returns: np.ndarray) -> np.ndarray:
    """[C] per eval context, the IQM over a reference agent's per-agent mean returns: the
    references' value under the same aggregate as the scores' in `anchored` (seed level)."""
    return _context_iqm(seed_matrix(returns)[None])[0]


MIN_SPAN_FRACTION = 0.05  # a context's |default - random| below 5% of the env's return scale: degenerate


def normalise(scores: np.ndarray, random_mean: np.ndarray, default_mean: np.ndarray,
              min_span_fraction: float = MIN_SPAN_FRACTION) -> np.ndarray:
    """(s - s_random) / (s_default - s_random), per context (the last axis of `scores`).

    Contexts that `degenerate` marks (the default agent no better than random, or better by less
    than `min_span_fraction` of the env's return scale) come out NaN: there the ratio would invert
    (a negative span ranks the methods backwards) or explode (a near-zero one), for every method alike.
    """
    r, d = np.asarray(random_mean, np.float64), np.asarray(default_mean, np.float64)
    ok = ~degenerate(r, d, min_span_fraction)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ok, (np.asarray(scores, np.float64) - r) / np.where(ok, d - r, 1.0), np.nan)


def return_scale(random_mean: np.ndarray, default_mean: np.ndarray) -> float:
    """The env's return scale: the largest |mean return| either reference reaches over the eval contexts."""
    return float(max(np.max(np.abs(random_mean)), np.max(np.abs(default_mean)), 1e-12))


def degenerate(random_mean: np.ndarray, default_mean: np.ndarray,
               min_span_fraction: float = MIN_SPAN_FRACTION) -> np.ndarray:
    """[C] bool: contexts whose span s_default - s_random is below `min_span_fraction` of the env's
    return scale (negative spans included). Chosen from the references alone, so every method
    loses the same contexts."""
    r, d = np.asarray(random_mean, np.float64), np.asarray(default_mean, np.float64)
    return (d - r) < min_span_fraction * return_scale(r, d)


def iqm(scores: np.ndarray) -> float:
    """Interquartile mean of all entries: the value of rliable's `aggregate_iqm` (scipy's
    `trim_mean(scores, 0.25, axis=None)`: the same partition and mean) for finite scores: one
    replication of `_iqm_rows`."""
    return float(_iqm_rows(np.asarray(scores, np.float64).reshape(1, -1))[0])


RESAMPLING = ("runs", "agents")


def iqm_intervals(score_dict: dict[str, np.ndarray], subsets: dict[str, np.ndarray], reps: int = 2000,
                  seed: int = 0, resample: str = "runs") -> dict[str, dict[str, tuple[float, float, float]]]:
    """IQM and its 95% percentile-bootstrap CI, per method and context subset.

    score_dict: method -> [N, C] (normalised) scores; subsets: name -> [C] bool mask. Returns
    method -> subset -> (point, low, high). Contexts with NaN scores are left out of each subset.
    resample: "runs", rliable's stratified bootstrap (each context's N runs redrawn on their own:
    the paper's protocol, right where a context's runs are independent of the other contexts');
    "agents", whole rows redrawn (arch's IID bootstrap): a row is one trained agent's scores on
    every context, which are not independent (see the module docstring). Each subset's bootstrap
    is seeded by `seed` alone. The numbers are rliable's and arch's, bit for bit (`_stratified`).
    """
    if resample not in RESAMPLING:
        raise ValueError(f"unknown resampling {resample!r}; valid: {', '.join(RESAMPLING)}")
    out: dict[str, dict[str, tuple[float, float, float]]] = {m: {} for m in score_dict}
    statistic = lambda x: _iqm_rows(x)[:, None]
    for name, mask in subsets.items():
        sub = {}
        for method, scores in score_dict.items():
            keep = np.asarray(mask) & np.all(np.isfinite(scores), 0)
            if keep.any():
                sub[method] = scores[:, keep]
        if not sub:
            continue
        if resample == "runs":
            cis = _stratified(sub, statistic, reps, seed)
        else:
            cis = {m: _agent_interval(x, statistic, reps, seed) for m, x in sub.items()}
        for method, x in sub.items():
            out[method][name] = (iqm(x), float(cis[method][0, 0]), float(cis[method][1, 0]))
    return out


def performance_profiles(score_dict: dict[str, np.ndarray], taus: np.ndarray, reps: int = 2000,
                         seed: int = 0) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Score distributions: fraction of scores > tau, with 95% stratified-bootstrap bands.

    The same function as rliable's `create_performance_profile`, with the bands of its
    `get_interval_estimates` seeded by `seed` (bit for bit). Returns (profiles [T], bands [2, T]).
    """
    taus = np.asarray(taus, np.float64)
    finite = {m: s[:, np.all(np.isfinite(s), 0)] for m, s in score_dict.items()}
    profiles = {m: _fractions_above(s[None], taus)[0] for m, s in finite.items()}
    bands = _stratified(finite, lambda x: _fractions_above(x, taus), reps, seed)
    return profiles, bands


# ---- differences and verdicts: a claim "a beats b" is decided by a CI of IQM(a) - IQM(b) ---------

VERDICTS = ("reproduced", "contradicted", "inconclusive")


def anchored(scores: np.ndarray, random_iqm: np.ndarray, default_iqm: np.ndarray,
             min_span_fraction: float = MIN_SPAN_FRACTION) -> float:
    """A method's normalised zero-shot score that gives the default agent exactly 1 and the random
    one exactly 0: at each context the IQM over its agents' mean returns, scores [N, C], normalised
    by the references' values under that same aggregate (`reference_iqm`), then the mean over the
    contexts that are not degenerate. (The paper's normalisation divides each score by the
    references' *mean* and takes the IQM of the normalised scores, under which the default agent
    does not score 1 against itself: its returns per context are skewed or bimodal.)"""
    return float(_anchored_rows(np.asarray(scores, np.float64)[None], random_iqm, default_iqm, min_span_fraction)[0])


def _anchored_rows(x: np.ndarray, random_iqm, default_iqm, min_span_fraction: float) -> np.ndarray:
    """[R, N, C] -> [R]: `anchored` of each replication."""
    per_context = normalise(_context_iqm(x), random_iqm, default_iqm, min_span_fraction)  # [R, C]
    if not np.isfinite(per_context).any():
        raise ValueError("every context is degenerate: no anchored score to compute")
    return np.nanmean(per_context, axis=1)


def anchored_difference(a: np.ndarray, b: np.ndarray, random_iqm: np.ndarray, default_iqm: np.ndarray,
                        reps: int = 2000, seed: int = 0,
                        min_span_fraction: float = MIN_SPAN_FRACTION) -> tuple[float, float, float]:
    """anchored(a) - anchored(b) of two methods' per-agent mean returns a [Na, C], b [Nb, C], with
    its 95% CI: each method's trained agents redrawn whole and independently (the references held
    fixed: they are the yardstick)."""
    statistic = lambda x: _anchored_rows(x, random_iqm, default_iqm, min_span_fraction)
    return _difference(np.asarray(a, np.float64), np.asarray(b, np.float64), statistic, reps, seed)


def _difference(a: np.ndarray, b: np.ndarray, statistic, reps: int, seed: int) -> tuple[float, float, float]:
    """statistic(a) - statistic(b) (statistic: [R, N, C] -> [R]) with its 95% percentile-bootstrap
    CI over whole agents (rows), each method's drawn independently of the other's."""
    generator = np.random.default_rng(seed)
    ia = generator.integers(len(a), size=(reps, len(a)), dtype=np.int64)
    ib = generator.integers(len(b), size=(reps, len(b)), dtype=np.int64)
    low, high = _percentile_interval((statistic(a[ia]) - statistic(b[ib]))[:, None])[:, 0]
    return float(statistic(a[None])[0] - statistic(b[None])[0]), float(low), float(high)


def iqm_difference(a: np.ndarray, b: np.ndarray, reps: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """IQM(a) - IQM(b) of two methods' per-agent score matrices a [Na, C], b [Nb, C] (the contexts
    finite in both), with its 95% percentile-bootstrap CI: each method's trained agents redrawn
    whole and independently of the other's (they are different agents; seed level)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    keep = np.all(np.isfinite(a), 0) & np.all(np.isfinite(b), 0)
    if not keep.any():
        raise ValueError("no context is finite for both methods: no difference to compute")
    return _difference(a[:, keep], b[:, keep], _iqm_rows, reps, seed)


def mean_interval(values: np.ndarray, reps: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """The mean of per-agent values [N] (NaNs left out) with its 95% percentile-bootstrap CI over
    agents (for paired differences: each agent's own difference between two conditions)."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan"), float("nan"), float("nan")
    draws = v[np.random.default_rng(seed).integers(v.size, size=(reps, v.size), dtype=np.int64)]
    low, high = _percentile_interval(draws.mean(1)[:, None])[:, 0]
    return float(v.mean()), float(low), float(high)


def mean_difference(a: np.ndarray, b: np.ndarray, reps: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """mean(a) - mean(b) of two methods' per-agent values a [Na], b [Nb] (NaNs left out), with its
    95% percentile-bootstrap CI, each method's agents redrawn independently (AUC, latent MSE)."""
    a, b = (np.asarray(x, np.float64) for x in (a, b))
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if a.size == 0 or b.size == 0:
        return float("nan"), float("nan"), float("nan")
    generator = np.random.default_rng(seed)
    da = a[generator.integers(a.size, size=(reps, a.size), dtype=np.int64)].mean(1)
    db = b[generator.integers(b.size, size=(reps, b.size), dtype=np.int64)].mean(1)
    low, high = _percentile_interval((da - db)[:, None])[:, 0]
    return float(a.mean() - b.mean()), float(low), float(high)


def verdict(interval, margin: float | None = None) -> str:
    """The verdict on a claim from the CI (point, low, high) of its difference, oriented so that
    the paper's direction is positive. A claim "a beats b": reproduced if the CI excludes 0 above,
    contradicted if it excludes 0 below, else inconclusive. A claim "a matches b" (`margin`, stated
    before looking): reproduced if the CI lies inside (-margin, margin), contradicted if it lies
    wholly outside it, else inconclusive."""
    _, low, high = interval
    if not (np.isfinite(low) and np.isfinite(high)):
        return "inconclusive"
    if margin is None:
        return "reproduced" if low > 0 else "contradicted" if high < 0 else "inconclusive"
    if -margin < low and high < margin:
        return "reproduced"
    return "contradicted" if low >= margin or high <= -margin else "inconclusive"


# ---- the bootstraps, vectorised over replications ----------------------------------------------
# rliable 1.2.0 and arch call the statistic once per replication in Python: 2000 calls per method
# and subset (Ant on the 2-core CPU: its four IQM measures 9.75 s, its profiles 2.31 s, of 34.7 s
# of measures in one process; 3.26 s and 0.63 s here). Here every replication's draws come from
# the same generator calls in the same order (a generator's draws for r replications at once are
# those of r calls one by one), the statistic runs on all of them as one array, and the
# percentiles are arch's: the intervals are the libraries' to the bit (tests compare them).

_BLOCK = 1 << 23  # resampled values per block of replications (64 MB of float64), whatever N is


def _iqm_rows(x: np.ndarray) -> np.ndarray:
    """[R, ...] -> [R]: `iqm` of each replication (the same partition and mean per row)."""
    return _context_iqm(x.reshape(len(x), -1, 1))[:, 0]


def _context_iqm(x: np.ndarray) -> np.ndarray:
    """[R, N, C] -> [R, C]: each replication's IQM over its N rows at each context (scipy's
    `trim_mean(.., 0.25)` partition: the lowest and highest int(N / 4) left out)."""
    n = x.shape[1]
    low = int(0.25 * n)
    return np.mean(np.partition(x, (low, n - low - 1), axis=1)[:, low:n - low], axis=1)


def _fractions_above(x: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """[R, ...] -> [R, T]: the fraction of each replication's scores above each tau, counted in its
    sorted scores (the same count, so the same float, as the mean of `x > tau`; Ant's profiles
    in 0.63 s instead of 1.73 s comparing every score with each of the 41 taus)."""
    a = np.sort(x.reshape(len(x), -1), axis=1)
    n = a.shape[1]
    return np.array([n - np.searchsorted(row, taus, side="right") for row in a]) / n


def _percentile_interval(results: np.ndarray) -> np.ndarray:
    """[reps, K] replications -> [2, K]: arch's 95% percentile interval (its alpha, its calls)."""
    alpha = (1.0 - 0.95) / 2
    q = [100 * alpha, 100 * (1.0 - alpha)]
    return np.array([np.percentile(results[:, i], q) for i in range(results.shape[1])]).T


def _replicate(statistic, draw, reps: int, per_rep: int) -> np.ndarray:
    """[reps, K] of `statistic` over `draw(r)` (r replications' resamples), r bounded by _BLOCK."""
    step = max(1, _BLOCK // max(per_rep, 1))
    return np.concatenate([statistic(draw(min(step, reps - start))) for start in range(0, reps, step)])


def _stratified(score_dict: dict[str, np.ndarray], statistic, reps: int, seed: int) -> dict:
    """rliable's `get_interval_estimates` (percentile, 95%) with the global NumPy generator seeded
    by `seed` for the call, as `np.random.RandomState(seed)`: each method in turn draws, per
    replication, an [N, C] index of runs from its context's own N (`StratifiedBootstrap`).
    statistic: [R, N, C] -> [R, K]."""
    state = np.random.RandomState(seed)
    out = {}
    for method, scores in score_dict.items():
        n, c = scores.shape
        columns = np.arange(c)
        draw = lambda r: scores[state.choice(n, (r, n, c), replace=True), columns]
        out[method] = _percentile_interval(_replicate(statistic, draw, reps, scores.size))
    return out


def _agent_interval(scores: np.ndarray, statistic, reps: int, seed: int) -> np.ndarray:
    """[2, K] 95% percentile CI of `statistic` ([R, N, C] -> [R, K]) over bootstrap draws of whole
    rows of `scores` [N, C]: arch's `IIDBootstrap(scores, seed=np.random.default_rng(seed))`."""
    generator = np.random.default_rng(seed)
    n = len(scores)
    draw = lambda r: scores[generator.integers(n, size=(r, n), dtype=np.int64)]
    return _percentile_interval(_replicate(statistic, draw, reps, scores.size))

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


def identification_curve(loss: np.ndarray, window: int = 100) -> dict[str, np.ndarray]:
    """The two-phase predictive fit's prediction loss [R, steps] as means over windows of `window`
    gradient steps: `identification_step` [W] (steps at each window's end), `identification_loss` [R, W]."""
    loss = np.asarray(loss, np.float64)
    starts = np.arange(0, loss.shape[1], window)
    ends = np.minimum(starts + window, loss.shape[1])
    means = np.stack([loss[:, a:e].mean(1) for a, e in zip(starts, ends)], 1) if starts.size else \
        np.zeros((loss.shape[0], 0))
    return {"identification_step": ends, "identification_loss": means}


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
