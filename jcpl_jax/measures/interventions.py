"""Does the policy act on a latent that carries the context? The measures of the latent
interventions (`evaluation.evaluate_interventions`).

Every latent-using run is evaluated on C_eval four times with the same episode keys: `inferred`
(Algorithm 2), and with its latent held fixed from the first step at `own` (its mean latent at
that context), `swapped` (its mean latent at the mirrored context) and `mean` (its mean latent
over C_eval). If the policy uses a latent that carries the context, `swapped` falls below `own`;
if the latent carries nothing the policy uses, they tie. Two measures of the latent itself, from
the latents at the ordinary evaluation's episode ends: its `spread` (the share of its variance that
lies between contexts: 0 when it is the same at every context, 1 when it differs only between
them) and a linear (ridge) probe's cross-validated R^2 of the context from it.
"""

from __future__ import annotations

import numpy as np

from jcpl_jax.measures import metrics

CONDITIONS = ("inferred", "own", "swapped", "mean")
DIFFERENCES = {  # name -> (minuend, subtrahend) of a paired, per-agent difference of mean return
    "own_minus_swapped": ("own", "swapped"),
    "own_minus_mean": ("own", "mean"),
    "inferred_minus_own": ("inferred", "own"),
}


def latent_spread(latents: np.ndarray) -> np.ndarray:
    """[seeds] share of each agent's latent variance (over its eval episodes, summed over the
    latent's dimensions) that lies between the eval contexts' means; NaN for a constant latent.
    latents: [seeds, contexts, episodes, L]."""
    z = np.asarray(latents, np.float64)
    between = z.mean(2).var(1).sum(-1)  # [seeds]
    total = z.reshape(z.shape[0], -1, z.shape[-1]).var(1).sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 1e-12, between / np.maximum(total, 1e-300), np.nan)


def probe_r2(latents: np.ndarray, contexts: np.ndarray, folds: int = 5, seed: int = 0) -> np.ndarray:
    """[seeds] cross-validated R^2 of a linear probe of the context value from the latent at each
    eval episode's end: ridge regression on the latent's dimensions standardised (its strength
    chosen by leave-one-out within each training fold), out-of-fold predictions of `folds`
    shuffled folds clipped to the training contexts' range, 1 - SSE / SST (below 0 where the probe
    predicts worse than the contexts' mean). Dimensions that barely move are left out and the rest
    standardised under a ridge, so that a latent which barely varies gives a probe near 0, not the
    exploding coefficients of least squares on it. NaN for a constant latent (`hidden`'s zeros).
    Vector contexts (C, d): the mean over the features of each one's R^2."""
    if np.ndim(contexts) == 2:
        return np.mean([probe_r2(latents, np.asarray(contexts)[:, j], folds, seed)
                        for j in range(np.shape(contexts)[1])], 0)
    from sklearn.linear_model import RidgeCV
    from sklearn.model_selection import KFold
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    z = np.asarray(latents, np.float64)
    seeds, c, e = z.shape[:3]
    y = np.repeat(np.asarray(contexts, np.float64), e)
    out = np.full(seeds, np.nan)
    for s in range(seeds):
        x = z[s].reshape(c * e, -1)
        if not np.isfinite(x).all():
            continue
        std = x.std(0)
        x = x[:, std > max(1e-6 * std.max(), 1e-9)]  # a dimension that barely moves carries nothing to probe
        if x.shape[1] == 0:
            continue
        pred = np.empty_like(y)
        for train, test in KFold(min(folds, len(y)), shuffle=True, random_state=seed).split(x):  # fewer latents than folds: one each
            probe = make_pipeline(StandardScaler(), RidgeCV(alphas=np.logspace(-3, 4, 15))).fit(x[train], y[train])
            # inside the training contexts' range: an outlying latent (an episode that ended at its
            # first steps) must not extrapolate the probe to contexts that do not exist
            pred[test] = np.clip(probe.predict(x[test]), y[train].min(), y[train].max())
        out[s] = 1.0 - np.sum((y - pred) ** 2) / np.sum((y - y.mean()) ** 2)
    return out


def measures(returns: dict[str, dict[str, np.ndarray]], latents: dict[str, np.ndarray], contexts: np.ndarray,
             reps: int = 2000, seed: int = 0) -> dict:
    """The intervention measures per label, as a summary's JSON.

    returns: condition (CONDITIONS) -> label -> raw returns [seeds, contexts, episodes];
    latents: label -> [seeds, contexts, episodes, L]. Per label: `mean_return` per condition and
    each of DIFFERENCES as (point, low, high), the mean over agents with a 95% bootstrap CI over
    agents (each agent's difference is paired: the same episodes' keys under both conditions);
    `per_context` per condition [C] mean over agents and episodes; `latent_spread` and `probe_r2`
    likewise as (point, low, high) over agents; `seeds`."""
    out = {}
    for label in returns["inferred"]:
        per_agent = {c: np.asarray(returns[c][label], np.float64).mean((1, 2)) for c in CONDITIONS}
        entry = {
            "mean_return": {c: metrics.mean_interval(v, reps, seed) for c, v in per_agent.items()},
            **{name: metrics.mean_interval(per_agent[a] - per_agent[b], reps, seed)
               for name, (a, b) in DIFFERENCES.items()},
            "per_context": {c: np.asarray(returns[c][label], np.float64).mean((0, 2)).tolist() for c in CONDITIONS},
            "latent_spread": metrics.mean_interval(latent_spread(latents[label]), reps, seed),
            "probe_r2": metrics.mean_interval(probe_r2(latents[label], contexts, seed=seed), reps, seed),
            "seeds": int(per_agent["inferred"].size),
        }
        entry["reading"] = reading(entry["own_minus_swapped"])
        out[label] = entry
    return out


def reading(own_minus_swapped) -> str:
    """What own - swapped's CI says, in words."""
    v = metrics.verdict(own_minus_swapped)
    if v == "reproduced":
        return "swapping lowers the return: the policy uses a latent that carries the context"
    if v == "contradicted":
        return "swapping raises the return: the latent it infers at a context serves it worse than the mirrored one"
    return "no difference shown: the policy does not demonstrably use what the latent carries"


def table(summaries: list[dict]) -> str:
    """The interventions table of the summaries that hold them, as Markdown."""
    rows = [(s["env"], label, m) for s in summaries for label, m in s.get("interventions", {}).items()]
    if not rows:
        return ""
    f = metrics.format_interval
    lines = ["**Latent interventions.** Mean raw return per agent with its latent held at another context's "
             "(own - swapped) or at its mean over C_eval (own - mean), paired per agent [95% bootstrap CI over "
             "agents]; the latent's spread between contexts and a linear probe's R^2 of the context (5-fold CV).",
             "", "| env | method | own - swapped | own - mean | inferred - own | spread | probe R^2 | reading |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for env, label, m in rows:
        lines.append(f"| {env} | {label} | {f(m['own_minus_swapped'])} | {f(m['own_minus_mean'])} | "
                     f"{f(m['inferred_minus_own'])} | {f(m['latent_spread'])} | {f(m['probe_r2'])} | {m['reading']} |")
    return "\n".join(lines)
