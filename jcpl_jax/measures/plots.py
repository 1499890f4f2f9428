"""The paper's figures (matplotlib, saved as PNG and PDF): violins of raw zero-shot returns per
eval context, IQM bars with CIs, performance profiles, learning and loss curves with seed bands,
2-D latents coloured by context, and a per-context measure with seed bands (Ant's forward
velocity per mass). Every function returns a Figure; `save` writes it.
"""

from __future__ import annotations

import io
import os

import matplotlib.pyplot as plt  # headless, matplotlib picks Agg by itself; in a notebook, inline
import numpy as np
from matplotlib.colors import LogNorm, Normalize
from matplotlib.patches import Patch
from PIL import Image  # matplotlib's own dependency

from jcpl_jax.contexts import ContextSet, format_context

COLOURS = {"hidden": "#7f7f7f", "explicit": "#2ca02c", "predictive": "#1f77b4", "jcpl": "#d62728",
           "default": "#9467bd", "random": "#bcbd22"}
_EXTRA = ["#ff7f0e", "#8c564b", "#e377c2", "#17becf", "#aec7e8", "#ffbb78"]


def colour(label: str, i: int = 0) -> str:
    return COLOURS.get(label, _EXTRA[i % len(_EXTRA)])


def save(fig, path: str) -> list[str]:
    """Writes `path`.png and `path`.pdf; returns both paths.

    The PNG is a 256-colour palette image (about a third of the RGBA bytes, no visible loss for
    these line and violin plots), so committed results folders stay small; the PDF is vector.
    """
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=150, bbox_inches="tight")
    fig.savefig(f"{path}.pdf", bbox_inches="tight")
    plt.close(fig)
    palette(Image.open(buf)).save(f"{path}.png", optimize=True)
    return [f"{path}.png", f"{path}.pdf"]


def palette(image):
    """A PIL image as a 256-colour palette image (median cut on its RGB values)."""
    return image.convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT)


MAX_WIDTH = 24.0  # inches: a figure over many eval contexts (a 2-feature grid) stays drawable


def _context_ticks(contexts) -> list[str]:
    return [format_context(c) for c in contexts]


def _set_context_ticks(ax, contexts, **kwargs) -> None:
    """Ticks at each eval context's index; upright labels only where there are few (vectors, or more
    than 12 contexts, are turned on their side)."""
    side = len(contexts) > 12 or np.ndim(contexts) == 2
    ax.set_xticks(np.arange(len(contexts)), _context_ticks(contexts), rotation=90 if side else 0,
                  **({"fontsize": "x-small"} if side else {}) | kwargs)


def violins(returns: dict[str, np.ndarray], cs: ContextSet, contexts: np.ndarray,
            interpolation: np.ndarray):
    """Raw returns [seeds, contexts, episodes] per method, one violin per (context, method)."""
    labels = list(returns)
    width = 0.8 / len(labels)
    fig, ax = plt.subplots(layout="constrained",
                           figsize=(min(MAX_WIDTH, max(8, 1.1 * len(contexts) * max(1, len(labels) / 3))), 4.5))
    for i in np.flatnonzero(interpolation):
        ax.axvspan(i - 0.5, i + 0.5, color="0.93", zorder=0)
    for j, label in enumerate(labels):
        r = np.asarray(returns[label])
        data = [r[:, c, :].ravel() for c in range(r.shape[1])]
        pos = np.arange(len(contexts)) - 0.4 + width * (j + 0.5)
        parts = ax.violinplot(data, positions=pos, widths=width * 0.95, showmedians=True, showextrema=False)
        for body in parts["bodies"]:
            body.set_facecolor(colour(label, j))
            body.set_alpha(0.7)
        parts["cmedians"].set_color("black")
    _set_context_ticks(ax, contexts)
    ax.set_xlabel(f"{cs.label} (grey: interpolation, inside C_train)")
    ax.set_ylabel("episodic return (zero-shot)")
    ax.set_title(f"{cs.env}: zero-shot returns per eval context")
    handles = [Patch(color=colour(l, j), label=l) for j, l in enumerate(labels)]
    ax.legend(handles=handles, loc="best", fontsize="small")
    return fig


def iqm_bars(intervals: dict[str, dict[str, tuple[float, float, float]]], env: str):
    """IQM of normalised scores with 95% CIs, grouped by context subset."""
    labels = list(intervals)
    subsets = ["interpolation", "extrapolation", "all"]
    width = 0.8 / len(labels)
    fig, ax = plt.subplots(layout="constrained", figsize=(7, 4))
    for j, label in enumerate(labels):
        xs, ys, errs = [], [], [[], []]
        for k, sub in enumerate(subsets):
            if sub in intervals[label]:
                p, lo, hi = intervals[label][sub]
                xs.append(k - 0.4 + width * (j + 0.5))
                ys.append(p)
                errs[0].append(p - lo)
                errs[1].append(hi - p)
        ax.bar(xs, ys, width * 0.9, yerr=errs, capsize=3, color=colour(label, j), label=label)
    ax.axhline(1.0, color="black", lw=0.8, ls="--")
    ax.axhline(0.0, color="black", lw=0.8)
    ax.set_xticks(range(len(subsets)), subsets)
    ax.set_xlabel("eval contexts")
    ax.set_ylabel("IQM of normalised score (1 = default agent, 0 = random)")
    ax.set_title(f"{env}: IQM with 95% stratified-bootstrap CIs")
    ax.legend(fontsize="small")
    return fig


def profiles(taus: np.ndarray, curves: dict[str, np.ndarray], bands: dict[str, np.ndarray], env: str):
    """Performance profiles: fraction of runs with normalised score > tau, with CI bands."""
    fig, ax = plt.subplots(layout="constrained", figsize=(6, 4))
    for j, label in enumerate(curves):
        ax.plot(taus, curves[label], color=colour(label, j), label=label)
        ax.fill_between(taus, bands[label][0], bands[label][1], color=colour(label, j), alpha=0.2)
    ax.set_xlabel("normalised score threshold tau")
    ax.set_ylabel("fraction of runs with score > tau")
    ax.set_title(f"{env}: performance profiles (all eval contexts)")
    ax.set_ylim(0, 1.02)
    ax.legend(fontsize="small")
    return fig


def _band(ax, x, y, label, j):
    """Mean over seeds (rows of y) with a 95% CI of the mean (normal approximation)."""
    y = np.asarray(y, np.float64)
    ok = np.isfinite(y).any(0)
    with np.errstate(invalid="ignore"):
        mean = np.nanmean(y[:, ok], 0)
        n = np.maximum(np.isfinite(y[:, ok]).sum(0), 1)
        half = 1.96 * np.nanstd(y[:, ok], 0) / np.sqrt(n)
    ax.plot(x[ok], mean, color=colour(label, j), label=label, marker="o" if ok.sum() <= 3 else None)
    ax.fill_between(x[ok], mean - half, mean + half, color=colour(label, j), alpha=0.2)


def per_context(values: dict[str, np.ndarray], cs: ContextSet, contexts: np.ndarray, interpolation: np.ndarray,
                ylabel: str, what: str):
    """A zero-shot measure [seeds, contexts, episodes] per method: each agent's mean over its
    episodes, then the mean over agents per eval context with a 95% CI band."""
    fig, ax = plt.subplots(layout="constrained", figsize=(min(MAX_WIDTH, max(6.5, 0.6 * len(contexts))), 4))
    for i in np.flatnonzero(interpolation):
        ax.axvspan(i - 0.5, i + 0.5, color="0.93", zorder=0)
    for j, label in enumerate(values):
        _band(ax, np.arange(len(contexts)), np.asarray(values[label], np.float64).mean(2), label, j)
    _set_context_ticks(ax, contexts)
    ax.set_xlabel(f"{cs.label} (grey: interpolation, inside C_train)")
    ax.set_ylabel(ylabel)
    ax.set_title(f"{cs.env}: {what} per eval context (mean over seeds, 95% CI)")
    ax.legend(fontsize="small")
    return fig


CONDITION_STYLES = {"inferred": ("black", "-"), "own": ("#1f77b4", "--"), "swapped": ("#d62728", "-"),
                    "mean": ("#7f7f7f", ":")}


def interventions(returns: dict[str, dict[str, np.ndarray]], cs: ContextSet, contexts: np.ndarray,
                  interpolation: np.ndarray):
    """Return per eval context under each latent condition (condition -> label -> [seeds, C, E]),
    one panel per method: mean over agents with a 95% CI band. `swapped` below `own` is a policy
    that acts on what its latent carries."""
    labels = list(next(iter(returns.values())))
    fig, axes = plt.subplots(1, len(labels), layout="constrained", squeeze=False, sharey=True,
                             figsize=(min(MAX_WIDTH, max(6.5, 0.6 * len(contexts)) * min(len(labels), 3) / 1.5), 4))
    x = np.arange(len(contexts))
    for ax, label in zip(axes[0], labels):
        for i in np.flatnonzero(interpolation):
            ax.axvspan(i - 0.5, i + 0.5, color="0.93", zorder=0)
        for condition, (c, style) in CONDITION_STYLES.items():
            y = np.asarray(returns[condition][label], np.float64).mean(2)
            n = max(len(y), 1)
            mean, half = y.mean(0), 1.96 * y.std(0) / np.sqrt(n)
            ax.plot(x, mean, color=c, linestyle=style, label=condition)
            ax.fill_between(x, mean - half, mean + half, color=c, alpha=0.12)
        _set_context_ticks(ax, contexts, fontsize="small")
        ax.set_title(label)
    fig.supxlabel(f"{cs.label} (grey: interpolation, inside C_train)", fontsize="medium")
    axes[0][0].set_ylabel("zero-shot return (mean over seeds, 95% CI)")
    axes[0][0].legend(fontsize="small", title="latent")
    fig.suptitle(f"{cs.env}: latent interventions (own: the latent it infers here; swapped: the one it infers "
                 f"at the mirrored context; mean: its mean over C_eval)", fontsize="medium")
    return fig


def learning_curves(step: np.ndarray, returns: dict[str, np.ndarray], env: str):
    """Mean training episodic return over seeds vs env steps, 95% CI band."""
    fig, ax = plt.subplots(layout="constrained", figsize=(6.5, 4))
    for j, label in enumerate(returns):
        _band(ax, np.asarray(step), returns[label], label, j)
    ax.set_xlabel("env steps")
    ax.set_ylabel("training episodic return")
    ax.set_title(f"{env}: learning curves (mean over seeds, 95% CI)")
    ax.legend(fontsize="small")
    return fig


def loss_curves(step: np.ndarray, losses: dict[str, dict[str, np.ndarray]], env: str):
    """Critic and actor loss per method vs env steps (mean over seeds, 95% CI)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), layout="constrained")
    for ax, name in zip(axes, ("critic_loss", "actor_loss")):
        for j, label in enumerate(losses):
            _band(ax, np.asarray(step), losses[label][name], label, j)
        ax.set_xlabel("env steps")
        ax.set_ylabel(name.replace("_", " "))
        ax.set_title(f"{env}: {name.replace('_', ' ')}")
        ax.legend(fontsize="small")
    if any(np.nanmax(np.abs(losses[l]["critic_loss"])) > 100 * max(np.nanmedian(np.abs(losses[l]["critic_loss"])), 1e-9)
           for l in losses):
        axes[0].set_yscale("log")
    return fig


def latent_scatter(latents: dict[str, np.ndarray], contexts: np.ndarray, cs: ContextSet, seed_index: int = 0):
    """2-D latents at the end of each eval episode, coloured by context; one panel per method (and,
    for vector contexts, one row per feature, coloured by it)."""
    labels = list(latents)
    contexts = np.asarray(contexts, np.float64)
    columns = contexts.reshape(len(contexts), -1)  # (C, 1) or (C, d)
    rows = columns.shape[1]
    fig, axes = plt.subplots(rows, len(labels), figsize=(4.5 * len(labels), 4 * rows), squeeze=False,
                             layout="constrained")
    for row, (feature, unit, values) in enumerate(zip(cs.features, cs.unit.split("; "), columns.T)):
        positive = np.all(values > 0) and values.max() / values.min() > 50
        norm = LogNorm(values.min(), values.max()) if positive else Normalize(values.min(), values.max())
        for ax, label in zip(axes[row], labels):
            z = np.asarray(latents[label])[seed_index]  # (C, E, 2)
            c = np.broadcast_to(values[:, None], z.shape[:2])
            sc = ax.scatter(z[..., 0].ravel(), z[..., 1].ravel(), c=c.ravel(), cmap="viridis", norm=norm, s=10)
            ax.set_xlabel("latent 1")
            ax.set_ylabel("latent 2")
            ax.set_title(f"{cs.env} {label} (seed index {seed_index})")
        fig.colorbar(sc, ax=axes[row].tolist(), label=cs.label if rows == 1 else
                     f"{feature}{f' ({unit})' if unit else ''}")
    return fig


def grid_axes(contexts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """For (C, 2) contexts that form a full grid: (the first feature's values, the second's, (C,)
    flat index of each context's cell in the (n1, n2) grid); None otherwise."""
    contexts = np.asarray(contexts, np.float64)
    if contexts.ndim != 2 or contexts.shape[1] != 2:
        return None
    a, ia = np.unique(contexts[:, 0], return_inverse=True)
    b, ib = np.unique(contexts[:, 1], return_inverse=True)
    cell = ia * len(b) + ib
    if len(a) * len(b) != len(contexts) or len(np.unique(cell)) != len(contexts):
        return None
    return a, b, cell


def heatmap(values: dict[str, np.ndarray], cs: ContextSet, contexts: np.ndarray, interpolation: np.ndarray,
            what: str, centre: bool = False):
    """A per-context measure over a 2-feature grid of eval contexts, one panel per method:
    `values` label -> [C] (e.g. the IQM over agents of their mean return); the interpolation
    cells (inside C_train's box) outlined. `centre`: a diverging scale around 0 (a difference)."""
    a, b, cell = grid_axes(contexts)
    labels = list(values)
    grids = {l: np.full(len(a) * len(b), np.nan) for l in labels}
    for l in labels:
        grids[l][cell] = np.asarray(values[l], np.float64)
    finite = np.concatenate([g[np.isfinite(g)] for g in grids.values()] + [np.zeros(0)])
    lo, hi = (finite.min(), finite.max()) if finite.size else (0.0, 1.0)
    if centre:
        span = max(abs(lo), abs(hi), 1e-12)
        lo, hi = -span, span
    inside = np.zeros(len(a) * len(b), bool)
    inside[cell] = np.asarray(interpolation, bool)
    (f1, f2), (u1, u2) = cs.features, cs.unit.split("; ")
    fig, axes = plt.subplots(1, len(labels), figsize=(0.45 * len(b) * len(labels) + 2.5, 0.4 * len(a) + 2),
                             squeeze=False, layout="constrained")
    for ax, label in zip(axes[0], labels):
        image = ax.imshow(grids[label].reshape(len(a), len(b)), origin="lower", aspect="auto", vmin=lo, vmax=hi,
                          cmap="RdBu" if centre else "viridis")
        for k in np.flatnonzero(inside):
            i, j = divmod(k, len(b))
            ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="white", linewidth=1.2))
        ax.set_xticks(np.arange(len(b)), [f"{v:g}" for v in b], fontsize="small", rotation=90)
        ax.set_yticks(np.arange(len(a)), [f"{v:g}" for v in a], fontsize="small")
        ax.set_xlabel(f"{f2} ({u2})" if u2 else f2)
        ax.set_ylabel(f"{f1} ({u1})" if u1 else f1)
        ax.set_title(label)
    fig.colorbar(image, ax=axes[0].tolist(), label=what)
    fig.suptitle(f"{cs.env}: {what} over ({f1}, {f2}) (outlined: interpolation, inside C_train)", fontsize="medium")
    return fig
