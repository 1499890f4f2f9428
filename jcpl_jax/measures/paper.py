"""The paper's published numbers (to compare against, never to copy) and its claims, checked
against our results: `compare(summaries)` writes the Markdown of RESULTS.md.

A claim is *reproduced* when our 95% intervals separate in the paper's direction, *not
reproduced* when they separate the other way, *inconclusive* when they overlap.
"""

from __future__ import annotations

import numpy as np

from jcpl_jax.measures.metrics import format_interval

# Table 2: IQM of normalised scores, (interpolation, extrapolation, all)
IQM = {
    "cartpole": {"jcpl": (1.053, 1.085, 1.030), "predictive": (1.037, 1.005, 1.017)},
    "pendulum": {"jcpl": (1.013, -0.034, 0.384), "predictive": (0.468, -0.479, -0.104)},
    "mountaincar": {"jcpl": (0.321, -0.123, 0.092), "predictive": (0.579, 0.553, 0.589)},
    "ant": {"jcpl": (1.038, 1.064, 1.052), "predictive": (0.934, 0.946, 0.941)},
}
# Table 1: area under the training curve (the paper's own, undefined, units)
AUC = {
    "cartpole": {"hidden": 287170, "explicit": 283847, "predictive": 285018, "jcpl": 285528},
    "pendulum": {"hidden": -115649, "explicit": -80745, "predictive": -108771, "jcpl": -78892},
    "mountaincar": {"hidden": 1722, "explicit": 1104599, "predictive": 103512, "jcpl": 510677},
    "ant": {"hidden": 57552, "explicit": -20673, "predictive": 53651, "jcpl": 62282},
}
# Table 4: random-forest MSE of the context from the latent
LATENT_MSE = {
    "cartpole": {"predictive": 0.0013, "jcpl": 0.0003},
    "pendulum": {"predictive": 0.0006, "jcpl": 0.0008},
    "mountaincar": {"predictive": 24.89, "jcpl": 15.86},
    "ant": {"predictive": 1221.84, "jcpl": 1107.84},
}


def _verdict(better: tuple[float, float], worse: tuple[float, float]) -> str:
    """better/worse: (low, high) intervals of the method the paper says is better / worse."""
    if better[0] > worse[1]:
        return "reproduced"
    if better[1] < worse[0]:
        return "not reproduced"
    return "inconclusive (CIs overlap)"


def _seed_interval(values, reps: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """Mean over seeds and its 95% percentile-bootstrap interval."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    rng = np.random.default_rng(seed)
    means = rng.choice(v, size=(reps, v.size)).mean(1)
    return float(v.mean()), float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def claims(summaries: dict[str, dict], jcpl: str = "jcpl") -> list[tuple[str, str, str]]:
    """(claim, verdict, evidence) for each of the paper's claims our results can speak to.

    The verdict uses the paper's CIs (seeds x episodes as runs) and, where the summaries have them,
    adds the seed-level one (per-seed means as runs; `metrics.seed_matrix`) and the seed-level one
    of raw returns (no normalisation: every context, no references). `jcpl` names the label that
    stands for the paper's method (e.g. `jcpl-both`, Algorithm 1 as printed).
    """
    out = []
    kinds = (("iqm", ""), ("iqm_seed", "seed level"), ("iqm_raw_seed", "raw returns, seed level"))

    def intervals(env, key, a, b):
        s = summaries[env].get(key, {})
        return s.get(a, {}).get("all"), s.get(b, {}).get("all")

    def verdict(env, better, worse):
        parts = []
        for key, name in kinds:
            if key in summaries[env]:
                pa, pb = intervals(env, key, better, worse)
                v = "n/a (every context degenerate)" if pa is None or pb is None else _verdict(pa[1:], pb[1:])
                parts.append(f"{name}: {v}" if name else v)
        return "; ".join(parts)

    def line(env, a, b):
        text = []
        for key, name in kinds:
            if key in summaries[env]:
                pa, pb = intervals(env, key, a, b)
                text.append(f"{name + ': ' if name else ''}{a} {format_interval(pa, 'n/a')} vs {b} "
                            f"{format_interval(pb, 'n/a')}")
        return f"{env}: " + "; ".join(text)

    for env in ("cartpole", "pendulum", "ant"):
        if env in summaries:
            out.append((f"{jcpl} beats predictive identification in IQM on {env} (all eval contexts)",
                        verdict(env, jcpl, "predictive"), line(env, jcpl, "predictive")))
    if "mountaincar" in summaries:
        out.append((f"predictive identification beats {jcpl} in IQM on mountaincar",
                    verdict("mountaincar", "predictive", jcpl), line("mountaincar", "predictive", jcpl)))
    if "ant" in summaries:
        out.append((f"explicit context is worse than {jcpl} on ant (IQM, all eval contexts)",
                    verdict("ant", jcpl, "explicit"), line("ant", jcpl, "explicit")))
    for env, s in summaries.items():
        if env not in LATENT_MSE or not {jcpl, "predictive"} <= set(s["latent_mse"]):
            continue
        j = _seed_interval(s["latent_mse"][jcpl]["per_seed"])
        p = _seed_interval(s["latent_mse"]["predictive"]["per_seed"])
        evidence = f"{env}: MSE {jcpl} {j[0]:.4g} [{j[1]:.4g}, {j[2]:.4g}] vs predictive {p[0]:.4g} [{p[1]:.4g}, {p[2]:.4g}]"
        if env == "pendulum":  # the paper: predictive's latents are (slightly) better here
            out.append((f"predictive's latents predict the context better than {jcpl}'s on pendulum",
                        _verdict((-p[2], -p[1]), (-j[2], -j[1])), evidence))
        else:
            out.append((f"{jcpl}'s latents predict the context better than predictive's on {env}",
                        _verdict((-j[2], -j[1]), (-p[2], -p[1])), evidence))
    return out


def comparison_tables(summaries: dict[str, dict]) -> str:
    """Our Tables 1, 2 and 4 beside the paper's, as Markdown."""
    lines = ["### Table 2: IQM of normalised scores, ours [95% CI] vs the paper", "",
             "| env | method | interpolation | extrapolation | all | all, seed-level CI | paper (interp / extrap / all) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for env, s in summaries.items():
        for m in [m for m in s["iqm"] if m != "default"]:
            cells = [format_interval(s["iqm"][m].get(k)) for k in ("interpolation", "extrapolation", "all")]
            cells.append(format_interval(s.get("iqm_seed", {}).get(m, {}).get("all"), "-"))
            ref = IQM.get(env, {}).get(m)
            lines.append(f"| {env} | {m} | " + " | ".join(cells) + f" | {' / '.join(f'{x:.3f}' for x in ref) if ref else '-'} |")
    lines += ["", "### Table 1: area under the training curve (ours: return x 1000 env steps; the paper's units are undefined)", "",
              "| env | method | ours (mean over seeds) | paper |", "| --- | --- | --- | --- |"]
    for env, s in summaries.items():
        for m in [m for m in s["auc"] if m != "default"]:
            lines.append(f"| {env} | {m} | {s['auc'][m]['mean']:.1f} | {AUC.get(env, {}).get(m, '-')} |")
    lines += ["", "### Table 4: random-forest MSE of the context from the latent", "",
              "| env | method | ours (mean over seeds) | paper |", "| --- | --- | --- | --- |"]
    for env, s in summaries.items():
        for m in s["latent_mse"]:
            lines.append(f"| {env} | {m} | {s['latent_mse'][m]['mean']:.4g} | {LATENT_MSE.get(env, {}).get(m, '-')} |")
    return "\n".join(lines)


def ablation_tables(summaries: dict[str, dict]) -> str:
    """One Markdown table per ablation of `reproduce --ablations` that the summaries hold: each
    variant beside its base method, per env (IQM with both CIs, AUC, latent MSE)."""
    from jcpl_jax.algorithm.methods import ABLATIONS, VARIANTS

    out = []
    for flag, extra in ABLATIONS.items():
        labels = [VARIANTS[extra[0]][0], *extra]  # the base method, then its variants
        envs = [e for e, s in summaries.items() if all(l in s["iqm"] for l in labels)]
        if not envs:
            continue
        out += [f"#### `--ablations {flag}`", "",
                "| env | method | IQM, all [paper CI] | IQM, all [seed-level CI] | AUC | latent MSE |",
                "| --- | --- | --- | --- | ---: | ---: |"]
        for env in envs:
            s = summaries[env]
            for l in labels:
                seed_ci = format_interval(s.get("iqm_seed", {}).get(l, {}).get("all"), "-")
                mse = f"{s['latent_mse'][l]['mean']:.4g}" if l in s["latent_mse"] else "-"
                out.append(f"| {env} | {l} | {format_interval(s['iqm'][l]['all'])} | {seed_ci} | "
                           f"{s['auc'][l]['mean']:.1f} | {mse} |")
        out.append("")
    return "\n".join(out)


def compare(summaries: dict[str, dict], jcpl: str = "jcpl") -> str:
    """The comparison section of RESULTS.md: tables and one line per claim."""
    rows = ["| claim | verdict | evidence |", "| --- | --- | --- |"]
    rows += [f"| {c} | **{v}** | {e} |" for c, v, e in claims(summaries, jcpl)]
    return comparison_tables(summaries) + "\n\n### The paper's claims\n\n" + "\n".join(rows)
