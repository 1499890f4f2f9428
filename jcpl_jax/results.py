"""Run folders on disk: every file written atomically (temporary name, then rename).

A run folder holds `config.json` (the config and the seeds), `curves.npz` (learning and loss
curves, one row per run), `summary.json` and, after evaluation, `scores.npz` and `latents.npz`.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from typing import Any

import numpy as np

from jcpl_jax import divergence, metrics


_WRITES = {"enabled": True}


def disable_writes() -> None:
    """Makes every writer below a no-op: the processes of a multi-host job other than process 0."""
    _WRITES["enabled"] = False


def atomic_write(path: str, data: bytes) -> None:
    """Writes `data` to `path` so that a crash leaves either the old file or the new one."""
    if not _WRITES["enabled"]:
        return
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: str, obj: Any) -> None:
    atomic_write(path, (json.dumps(obj, indent=2, default=_json_default) + "\n").encode())


def read_json(path: str) -> Any:
    with open(path) as f:
        return json.load(f)


def write_npz(path: str, **arrays) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write(path, buf.getvalue())


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x)}")


STATUSES = ("running", "finished", "failed")


def set_status(out: str, status: str, reason: str = "") -> None:
    """Writes the run folder's `status` file: running, finished, or failed with the reason."""
    assert status in STATUSES, status
    atomic_write(os.path.join(out, "status"), (status + (f": {reason}" if reason else "") + "\n").encode())


def get_status(out: str) -> str | None:
    """The run folder's status word (running / finished / failed), None if it has none."""
    try:
        with open(os.path.join(out, "status")) as f:
            return f.read().split(":", 1)[0].strip() or None
    except FileNotFoundError:
        return None


def check_writable(folder: str) -> None:
    """Raises OSError unless a file can be created in `folder` (root ignores permission bits)."""
    fd, tmp = tempfile.mkstemp(prefix=".write-test-", dir=folder)
    os.close(fd)
    os.unlink(tmp)


def prepare_run_dir(out: str, config, labels, seeds) -> None:
    """Creates the run folder and writes `config.json`: the config, each run's method label and
    seed, and the JAX version and backend."""
    import jax

    if not _WRITES["enabled"]:
        return
    os.makedirs(out, exist_ok=True)
    check_writable(out)
    set_status(out, "running")
    write_json(os.path.join(out, "config.json"),
               {"config": config.to_dict(), "labels": list(labels), "seeds": list(seeds),
                "jax": jax.__version__, "backend": jax.default_backend()})


def write_training(out: str, config, sweep, result) -> dict:
    """Writes `curves.npz` and `summary.json` of a finished sweep; returns the summary."""
    b = result.budget
    curves = metrics.learning_curves(result.metrics, b.num_envs, b.warmup_iters, config.log_every)
    curves.update(metrics.identification_curve(result.identification_loss))
    write_npz(os.path.join(out, "curves.npz"), methods=np.array(sweep.labels),
              seeds=np.array(sweep.seeds), **curves)
    final = metrics.final_return(result.metrics)
    t = result.timings
    runs = len(sweep.seeds)
    summary = {
        "env": config.env,
        "methods": sorted(set(sweep.labels)),
        "seeds": sweep.seeds,
        "env_steps_per_run": b.env_steps,
        "gradient_updates_per_run": b.updates,
        "num_envs": b.num_envs,
        "final_return_per_run": final.tolist(),
        "final_return_mean": float(np.nanmean(final)) if np.isfinite(final).any() else None,
        "auc_per_run": metrics.auc(curves["step"], curves["episode_return"]).tolist(),
        # runs whose Q left the bound its rewards allow (jcpl_jax.divergence), with the first env step
        "diverged": divergence.describe(result.diverged_at, sweep.labels, sweep.seeds),
        "timings_s": t,
        "env_steps_per_s_sweep": b.learn_iters * b.num_envs * runs / max(t["learn"], 1e-9),
        "gradient_updates_per_s_sweep": b.updates * runs / max(t["learn"], 1e-9),
    }
    write_json(os.path.join(out, "summary.json"), summary)
    return summary


def add_evaluation(out: str, evaluation) -> dict:
    """Adds the zero-shot return per run (mean over eval contexts and episodes) to `summary.json`."""
    path = os.path.join(out, "summary.json")
    summary = read_json(path)
    returns = np.asarray(evaluation.returns)  # (runs, contexts, episodes)
    summary["eval_return_per_run"] = returns.mean((1, 2)).tolist()
    summary["eval_return_per_context"] = returns.mean((0, 2)).tolist()
    write_json(path, summary)
    return summary
