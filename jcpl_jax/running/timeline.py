"""When each stage of a long job ran, and beside what: spans (what, start, end) recorded from any
thread, written as <out>/timeline.json and drawn as <out>/timeline.png.

The grid overlaps its stages (env k+1's programs compile while env k trains, env k's measures run in
worker processes beside env k+1's training), so a slow stage is often slowed by another one. The
spans say which ran together: each env's preparation, training, evaluation and measures, and every
program the process built (`source`: "compiled", traced and compiled here, XLA's part possibly served
by JAX's cache, or loaded from the "program cache"), and each learning chunk
(its pace: a chunk slowed by what ran beside it is a longer bar), in seconds since the job's start.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time


from jcpl_jax import files

_LOCK = threading.Lock()
_SPANS: list[dict] = []  # every span of this process: {"what", "start", "end", ...}, perf_counter s


def add(what: str, start: float, end: float, **info) -> None:
    """One span, `start` and `end` in `time.perf_counter()` seconds; `info`: JSON-able details."""
    with _LOCK:
        _SPANS.append({"what": what, "start": start, "end": end, **info})


@contextlib.contextmanager
def span(what: str, **info):
    """Records the enclosed block as a span (also when it raises)."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        add(what, t0, time.perf_counter(), **info)


def since(t0: float) -> list[dict]:
    """The spans that started at or after `t0`, their times in seconds since `t0`, by start."""
    with _LOCK:
        spans = [dict(s, start=s["start"] - t0, end=s["end"] - t0) for s in _SPANS if s["start"] >= t0]
    return sorted(spans, key=lambda s: s["start"])


def _lane(stage: str) -> str:
    """The row a stage is drawn in: the driver's own stages share one (they never overlap)."""
    return "driver" if stage in ("prepare", "train", "evaluate", "measures") else stage


def write(out: str, spans: list[dict]) -> list[str]:
    """<out>/timeline.json and <out>/timeline.png (one bar per span; a row per env and lane: the
    driver's stages, the measures' worker, each program); returns the paths."""
    import matplotlib.patches
    import matplotlib.pyplot as plt

    path = os.path.join(out, "timeline.json")
    files.write_json(path, [{k: round(v, 3) if isinstance(v, float) else v for k, v in s.items()} for s in spans])
    parts = [s["what"].partition(": ")[::2] for s in spans]  # (env, stage)
    rows = list(dict.fromkeys(f"{env}: {_lane(stage)}" for env, stage in parts))
    rows.sort(key=lambda r: [env for env, _ in parts].index(r.split(": ")[0]))  # grouped by env
    stages = list(dict.fromkeys(stage for _, stage in parts))
    cmap = plt.get_cmap("tab20")
    fig, ax = plt.subplots(figsize=(12, 0.8 + 0.28 * len(rows)))
    for s, (env, stage) in zip(spans, parts):
        ax.broken_barh([(s["start"], max(s["end"] - s["start"], 1e-3))], (rows.index(f"{env}: {_lane(stage)}") - 0.4, 0.8),
                       facecolor=cmap(stages.index(stage) % 20), label=stage, linewidth=0.5,
                       **({"hatch": "///", "edgecolor": "0.3"} if s.get("source") == "compiled" else {"edgecolor": "white"}))
    handles, labels = ax.get_legend_handles_labels()
    unique = {}
    for label, handle in zip(labels, handles):  # each stage's first bar: plain unless nothing came from a cache
        unique.setdefault(label, handle)
    if any(s.get("source") == "compiled" for s in spans):  # a program the program cache did not give
        unique["hatched: compiled here"] = matplotlib.patches.Patch(facecolor="white", hatch="///", edgecolor="0.3")
    ax.legend(unique.values(), unique.keys(), loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=8)
    ax.set_yticks(range(len(rows)), rows, fontsize=8)
    ax.invert_yaxis()
    ax.grid(axis="x", alpha=0.3)
    ax.set_xlabel("seconds since the start")
    ax.set_title("what ran when (bars at the same time ran together)")
    png = os.path.join(out, "timeline.png")
    fig.savefig(png, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return [path, png]
