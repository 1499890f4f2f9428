"""Every claim of the paper our results can speak to, decided by a CI of the difference.

A claim compares two methods: "a beats b" (the paper's direction) or "a matches b". Its evidence is
the difference of the two methods' aggregates with a 95% bootstrap CI, trained agents of each
method redrawn independently (seed level: the agent is the unit that was trained):

- zero-shot score (Table 2; per subset): the anchored normalised score (`metrics.anchored`: per
  context the IQM over agents, normalised by the references' values under the same IQM, so the
  default agent scores exactly 1 and random 0; mean over contexts), unless the env's
  normalisation is degenerate at some eval context (the default agent no better than random
  there, `metrics.degenerate`): then the IQM of the per-agent mean raw returns, and it says so;
- training AUC (Table 1): mean over agents; latent MSE (Table 4): mean over agents.

Verdict (`metrics.verdict`): reproduced if the CI excludes 0 in the paper's direction,
contradicted if it excludes 0 the other way, inconclusive otherwise. "Matches" claims use an
equivalence margin fixed here, before any result was read: MATCH_MARGIN of the env's AUC scale
(the largest |mean AUC| of its methods).
"""

from __future__ import annotations

import os

import numpy as np

from jcpl_jax import files
from jcpl_jax.measures import metrics, paper, references, report

MATCH_MARGIN = 0.10  # "jcpl reaches explicit's training performance": within 10% of the env's AUC scale


def _seed_scores(env_dir: str, first: int | None = None) -> dict:
    """Per-label per-agent mean returns [seeds, C] (each label's `first` agents; None: all), the
    random and default references' per-context IQMs [C] (`metrics.anchored`'s yardstick), the
    subsets' masks and which contexts the references leave degenerate."""
    d = report.load_env(env_dir)
    refs = [references.load(env_dir, d["env"], kind, d["contexts"], steps, d["ant_mass"], metrics.reference_iqm)
            for kind, steps in (("random", None), ("default", d["train_steps"]))]
    raw = {l: metrics.seed_matrix(r[:first]) for l, r in d["returns"].items()}
    return {"raw": raw, "references": refs, "subsets": metrics.subset_masks(d["interpolation"].astype(bool)),
            "degenerate": d["contexts"][metrics.degenerate(*refs)].tolist()}


def _row(claim, paper_text, ours_text, interval, kind, margin=None, note=""):
    return {"claim": claim, "paper": paper_text, "ours": ours_text, "difference": list(interval), "measure": kind,
            "margin": margin, "verdict": metrics.verdict(interval, margin), "note": note}


def iqm_claims(env: str, env_dir: str, jcpl: str = "jcpl", reps: int = 2000, first: int | None = None) -> list[dict]:
    """Table 2 (jcpl vs predictive per subset) and, on Ant, explicit below both learned methods."""
    s = _seed_scores(env_dir, first)
    use_raw = bool(s["degenerate"])
    note = (f"raw returns: the normalisation is degenerate at c = {', '.join(f'{c:g}' for c in s['degenerate'])}"
            if use_raw else "")
    rows = []

    def compare(better, worse, subset, claim, paper_text):
        mask = s["subsets"][subset]
        a, b = s["raw"][better][:, mask], s["raw"][worse][:, mask]
        raw_diff = metrics.iqm_difference(a, b, reps)
        if use_raw:
            diff, ours, kind = raw_diff, f"{metrics.iqm(a):.3f} vs {metrics.iqm(b):.3f}", "IQM raw"
        else:
            refs = [r[mask] for r in s["references"]]
            diff = metrics.anchored_difference(a, b, *refs, reps=reps)
            ours = (f"{metrics.anchored(a, *refs):.3f} vs {metrics.anchored(b, *refs):.3f} "
                    f"(raw {raw_diff[0]:+.1f} [{raw_diff[1]:+.1f}, {raw_diff[2]:+.1f}])")
            kind = "anchored normalised"
        rows.append(_row(claim, paper_text, ours, diff, f"{kind}, {subset}", note=note))

    published = paper.IQM.get(env, {})
    if jcpl in s["raw"] and "predictive" in s["raw"] and published:
        for i, subset in enumerate(metrics.SUBSETS):
            j, p = published["jcpl"][i], published["predictive"][i]
            better, worse = (jcpl, "predictive") if j >= p else ("predictive", jcpl)
            compare(better, worse, subset, f"{env}: {better} > {worse} (Table 2, {subset})",
                    f"{max(j, p):.3f} vs {min(j, p):.3f}")
    if env == "ant" and "explicit" in s["raw"]:
        for other in (jcpl, "predictive"):
            if other in s["raw"]:
                compare(other, "explicit", "all", f"ant: {other} > explicit (IQM, all)", "substantially worse")
    return rows


def summary_claims(env: str, summary: dict, jcpl: str = "jcpl", reps: int = 2000, first: int | None = None) -> list[dict]:
    """Table 1 (AUC: jcpl above predictive on every env; the highest on Pendulum and Ant; matching
    explicit, Figure 3) and Table 4 (latent MSE) from an env's summary.json (each label's `first`
    agents; None: all)."""
    auc = {l: np.asarray(v["per_seed"], np.float64)[:first] for l, v in summary["auc"].items()}
    rows = []
    published = paper.AUC.get(env, {})
    if jcpl in auc and published:
        rivals = ["predictive"] + (["hidden", "explicit"] if env in ("pendulum", "ant") else [])
        for other in [r for r in rivals if r in auc]:
            rows.append(_row(f"{env}: {jcpl} > {other} (Table 1, AUC)",
                             f"{published['jcpl']} vs {published[other]}",
                             f"{np.nanmean(auc[jcpl]):.1f} vs {np.nanmean(auc[other]):.1f}",
                             metrics.mean_difference(auc[jcpl], auc[other], reps), "AUC, mean over agents"))
        if "explicit" in auc:
            margin = MATCH_MARGIN * max(abs(np.nanmean(a)) for a in auc.values())
            rows.append(_row(f"{env}: {jcpl} matches explicit in training (Figure 3; within {MATCH_MARGIN:.0%} of "
                             f"the AUC scale)", "same performance", f"{np.nanmean(auc[jcpl]):.1f} vs "
                             f"{np.nanmean(auc['explicit']):.1f} (margin {margin:.1f})",
                             metrics.mean_difference(auc[jcpl], auc["explicit"], reps), "AUC, mean over agents",
                             margin=margin))
    mse = {l: np.asarray(v["per_seed"], np.float64)[:first] for l, v in summary.get("latent_mse", {}).items()}
    published = paper.LATENT_MSE.get(env, {})
    if {jcpl, "predictive"} <= set(mse) and published:
        better, worse = (jcpl, "predictive") if published["jcpl"] <= published["predictive"] else ("predictive", jcpl)
        diff = metrics.mean_difference(mse[worse], mse[better], reps)  # positive: `better` has the lower MSE
        rows.append(_row(f"{env}: {better}'s latents predict the context better (Table 4, MSE)",
                         f"{min(published.values()):.4g} vs {max(published.values()):.4g}",
                         f"{np.mean(mse[better]):.4g} vs {np.mean(mse[worse]):.4g}", diff,
                         f"MSE of {worse} - {better}"))
    return rows


def env_claims(env: str, env_dir: str, jcpl: str = "jcpl", reps: int = 2000, first: int | None = None) -> list[dict]:
    """Every claim about `env` that its env folder (with a summary) can speak to, on each label's
    `first` agents (None: all; the references always whole)."""
    return (iqm_claims(env, env_dir, jcpl, reps, first)
            + summary_claims(env, files.read_json(os.path.join(env_dir, "summary.json")), jcpl, reps, first))


def all_claims(results: str, jcpl: str = "jcpl", reps: int = 2000) -> list[dict]:
    """Every claim, for each env folder of a results root that has a summary."""
    return [r for env in paper.IQM if os.path.exists(os.path.join(results, env, "summary.json"))
            for r in env_claims(env, os.path.join(results, env), jcpl, reps)]


def table(rows: list[dict], replicates: list[list[dict]] = ()) -> str:
    """The claims as Markdown: one row each, with its difference CI and verdict; with `replicates`
    (the rows of other results of the same experiment), a column of their verdicts, R(eproduced),
    C(ontradicted), I(nconclusive) or - (not there), in their order."""
    head = "| claim | paper | ours | difference [95% CI] | verdict |" + (" replicates |" if replicates else "")
    lines = [head, "| --- " * (head.count("|") - 1) + "|"]
    verdicts = [{r["claim"]: r["verdict"][0].upper() for r in rep} for rep in replicates]
    for r in rows:
        p, lo, hi = r["difference"]
        note = f" ({r['note']})" if r["note"] else ""
        line = (f"| {r['claim']} | {r['paper']} | {r['ours']} | {p:+.3g} [{lo:+.3g}, {hi:+.3g}], {r['measure']}{note} "
                f"| **{r['verdict']}** |")
        if replicates:
            line += " " + " / ".join(v.get(r["claim"], "-") for v in verdicts) + " |"
        lines.append(line)
    return "\n".join(lines)
