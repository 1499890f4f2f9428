"""The paper's tables as Markdown, from env summaries (`report.env_report`'s summary.json): Table 1
(AUC), Table 2 (IQM on interpolation / extrapolation / all, four kinds) and Table 4 (latent MSE),
and the interventions table where the summaries hold one."""

from __future__ import annotations

from jcpl_jax.contexts import format_context
from jcpl_jax.measures import interventions as interventions_lib
from jcpl_jax.measures import metrics

PAPER_METHODS = ("hidden", "explicit", "predictive", "jcpl")  # the columns of the paper's tables


def with_latents(per_label: dict) -> dict:
    """The labels whose method has a latent (predictive, jcpl and their variants)."""
    return {l: v for l, v in per_label.items() if l.split("-")[0] in ("predictive", "jcpl")}


def _columns(summaries: list[dict], key: str, preferred=PAPER_METHODS, keep=lambda label: True) -> list[str]:
    """The labels of `key` in any summary, and those `keep` accepts whose every seed was lost (`_cell`)."""
    seen = dict.fromkeys([l for s in summaries for l in s[key]] + [l for s in summaries for l in _lost(s, key) if keep(l)])
    return [m for m in preferred if m in seen] + [m for m in seen if m not in preferred and m != "default"]


def _lost(summary: dict, key: str) -> list[str]:
    """Labels of `summary` absent from its `key` because every seed went non-finite (`nonfinite`)."""
    return [l for l, seeds in summary.get("nonfinite", {}).items() if seeds and l not in summary[key]]


def _cell(summary: dict, key: str, label: str, fmt: str) -> str:
    """summary[key][label]['mean'] formatted; 'n/a' where every seed was lost, blank where not run."""
    if label in summary[key]:
        return format(summary[key][label]["mean"], fmt)
    return "n/a (non-finite)" if label in _lost(summary, key) else ""


def table1(summaries: list[dict]) -> str:
    """Table 1: area under the training curve of episodic return, mean over seeds."""
    cols = _columns(summaries, "auc")
    lines = ["**Table 1.** Area under the training curve of episodic return (return x 1000 env steps; "
             "mean over seeds).", "", "| env | " + " | ".join(cols) + " |", "| --- |" + " --- |" * len(cols)]
    for s in summaries:
        cells = [_cell(s, "auc", c, ".1f") for c in cols]
        lines.append(f"| {s['env']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


TABLE2_KINDS = {  # summary key -> title
    "iqm": "**Table 2.** IQM of normalised zero-shot scores [95% stratified-bootstrap CI over seeds x episodes] "
           "(1 = default agent, 0 = random; degenerate contexts left out).",
    "iqm_seed": "**Table 2 (seed level).** IQM of per-seed mean normalised scores [95% bootstrap CI over "
                "trained agents, each resampled with its scores on every context] (1 = default agent, "
                "0 = random; degenerate contexts left out).",
    "iqm_raw": "**Table 2 (raw returns).** IQM of raw zero-shot returns, no normalisation, every eval context "
               "[95% CI over seeds x episodes].",
    "iqm_raw_seed": "**Table 2 (raw returns, seed level).** IQM of per-seed mean raw returns [95% CI over "
                    "trained agents].",
}


def _method_cell(summary: dict, label: str) -> str:
    """The method's label, marked where some of its runs' Q diverged (`divergence`) or went
    non-finite and were left out (`nonfinite`)."""
    lost = summary.get("nonfinite", {}).get(label, [])
    total = summary["seeds"].get(label, 0) + len(lost)
    marks = [f"Q diverged: {len(bad)}/{total} seeds" for bad in [summary.get("diverged", {}).get(label, [])] if bad]
    marks += [f"non-finite: {len(lost)}/{total} seeds, left out"] if lost else []
    return f"{label} ({'; '.join(marks)})" if marks else label


def table2(summaries: list[dict], seed_level: bool = False, key: str | None = None) -> str:
    """Table 2: IQM with 95% CIs on interpolation / extrapolation / all.

    `key` picks the kind (TABLE2_KINDS): the paper's normalised scores and CI (`iqm`), its seed-level
    CI (`iqm_seed`, also `seed_level=True`), or raw returns (`iqm_raw`, `iqm_raw_seed`).
    """
    key = key or ("iqm_seed" if seed_level else "iqm")
    lines = [TABLE2_KINDS[key], "", "| env | method | interpolation | extrapolation | all |",
             "| --- | --- | --- | --- | --- |"]
    for s in summaries:
        if key not in s:  # a summary written before this kind existed
            continue
        for m in _columns([s], key, PAPER_METHODS + ("default",)):
            cells = [metrics.format_interval(s[key][m].get(sub)) if m in s[key] else "n/a" for sub in metrics.SUBSETS]
            lines.append(f"| {s['env']} | {_method_cell(s, m)} | " + " | ".join(cells) + " |")
        if key == "iqm" and s.get("degenerate_contexts"):
            lines.append(f"| {s['env']} | degenerate contexts (left out) | "
                         f"{', '.join(format_context(c) for c in s['degenerate_contexts'])} | | |")
    return "\n".join(lines)


def tables(summaries: list[dict]) -> str:
    """Tables 1, 2 (the paper's CIs, seed-level ones, raw returns) and 4, and the interventions
    table where the summaries hold one, as Markdown."""
    parts = [table1(summaries)] + [table2(summaries, key=k) for k in TABLE2_KINDS] + [table4(summaries)]
    return "\n\n".join(parts + [t for t in [interventions_lib.table(summaries)] if t])


def table4(summaries: list[dict]) -> str:
    """Table 4: random-forest MSE of predicting the context from the latent, mean over seeds."""
    cols = _columns(summaries, "latent_mse", ("predictive", "jcpl"), keep=lambda l: l in with_latents({l: 0}))
    protocols = {s.get("latent_protocol", "episode-end") for s in summaries}
    how = {"episode-end": "the latent at the end of each eval episode, 5-fold CV",
           "authors": "20 per-step latents of one episode per context, 5 random 80/20 splits (the authors' script)"}
    title = "**Table 4.** Mean squared error of a random forest predicting the context from the latent"
    if not cols:  # e.g. a grid of hidden and default only
        return f"{title}: no method with a latent (predictive, jcpl or a variant of them) was run."
    lines = [f"{title} ({'; '.join(how[p] for p in sorted(protocols))}; mean over seeds; context in its raw unit).",
             "", "| env | " + " | ".join(cols) + " |", "| --- |" + " --- |" * len(cols)]
    for s in summaries:
        cells = [_cell(s, "latent_mse", c, ".4g") for c in cols]
        lines.append(f"| {s['env']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
