"""Run folders on disk: their status and the results files a sweep writes (each atomically, `files`).

A run folder holds `config.json` (the config and the seeds), `curves.npz` (learning and loss
curves, one row per run), `summary.json` and, after evaluation, `scores.npz` and `latents.npz`.
"""

from __future__ import annotations

import os
import socket
import threading
import time

import numpy as np

from jcpl_jax import __version__, files
from jcpl_jax.measures import divergence, metrics


RUN_FILES = ("config.json", "status", "checkpoint", "summary.json", "scores.npz", "curves.npz")


def holds_run(out: str) -> bool:
    """Whether `out` holds (part of) a run: finished, failed or interrupted."""
    return any(os.path.exists(os.path.join(out, f)) for f in RUN_FILES)


def move_aside(out: str) -> str:
    """Renames the run folder `out` to `out.replaced-<time>` (one atomic rename); returns the new name."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    aside = f"{os.path.normpath(out)}.replaced-{stamp}"
    n = 1
    while os.path.exists(aside):
        aside, n = f"{os.path.normpath(out)}.replaced-{stamp}-{n}", n + 1
    os.rename(out, aside)
    return aside


STATUSES = ("running", "finished", "failed")
_STATUS_LOCK = threading.Lock()


def set_status(out: str, status: str, reason: str = "", heartbeat: dict | None = None) -> None:
    """Writes the run folder's `status` file: its first line is `running`, `finished`, or
    `failed: reason`; then `key: value` lines (host, pid, phase, heartbeat time) of the process."""
    assert status in STATUSES, status
    lines = [status + (f": {reason}" if reason else "")]
    info = heartbeat if heartbeat is not None else {"host": socket.gethostname(), "pid": os.getpid(),
                                                    "heartbeat": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    lines += [f"{k}: {v}" for k, v in info.items()]
    with files.critical(), _STATUS_LOCK:  # in this order: a stopping command's last status write cannot deadlock
        files.atomic_write(os.path.join(out, "status"), ("\n".join(lines) + "\n").encode())


def read_status(out: str) -> dict | None:
    """The status file as a dict: `state` (running / finished / failed), `reason`, and the writer's
    `host`, `pid`, `phase`, `heartbeat` where recorded; None if there is none."""
    try:
        with open(os.path.join(out, "status")) as f:
            lines = f.read().splitlines()
    except FileNotFoundError:
        return None
    if not lines:
        return None
    state, _, reason = lines[0].partition(":")
    info = {"state": state.strip(), "reason": reason.strip()}
    for line in lines[1:]:
        key, _, value = line.partition(": ")
        info[key.strip()] = value.strip()
    return info


def get_status(out: str) -> str | None:
    """The run folder's status word (running / finished / failed), None if it has none."""
    info = read_status(out)
    return None if info is None else info["state"] or None


STALE_AFTER_S = 120.0  # a running folder of another host whose heartbeat is older than this is stale


def is_stale(out: str) -> bool:
    """A `running` folder whose process is gone: on this host its pid is dead; on another, its
    heartbeat is older than STALE_AFTER_S (guard.RunGuard beats every 10 s)."""
    info = read_status(out)
    if info is None or info["state"] != "running":
        return False
    if info.get("host") == socket.gethostname() and info.get("pid", "").isdigit():
        pid = int(info["pid"])
        if pid == os.getpid():
            return False
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        except PermissionError:
            return False
        return False
    try:
        beat = time.mktime(time.strptime(info["heartbeat"][:19], "%Y-%m-%dT%H:%M:%S"))
    except (KeyError, ValueError):
        return True  # a `running` file without a heartbeat was written before heartbeats existed
    return time.time() - beat > STALE_AFTER_S


def describe_status(out: str) -> str:
    """One line for a reader: the status, or `stale (last heartbeat ..., pid ... on ... is gone)`."""
    info = read_status(out)
    if info is None:
        return "no status"
    if is_stale(out):
        where = f", pid {info['pid']} on {info['host']} is gone" if "pid" in info else ""
        return f"stale (last heartbeat {info.get('heartbeat', 'unknown')}{where}; phase {info.get('phase', '?')})"
    return info["state"] + (f": {info['reason']}" if info["reason"] else "")


def prepare_run_dir(out: str, config, labels, seeds, resolved: dict | None = None) -> None:
    """Creates the run folder and writes `config.json`: the config as given, the values it left to
    the env as the run uses them (`Trainer.resolved`), each run's method label and seed, and the
    JAX version and backend."""
    import jax

    if not files.writes_enabled():
        return
    os.makedirs(out, exist_ok=True)
    files.check_writable(out)
    files.write_json(os.path.join(out, "config.json"),
               {"config": config.to_dict(), "resolved": resolved or {}, "labels": list(labels), "seeds": list(seeds),
                "jax": jax.__version__, "backend": jax.default_backend(), "jcpl_jax": __version__})


def write_training(out: str, config, sweep, result) -> dict:
    """Writes `curves.npz` and `summary.json` of a finished sweep; returns the summary."""
    b = result.budget
    curves = metrics.learning_curves(result.metrics, b.num_envs, b.warmup_iters, config.log_every)
    curves.update(metrics.identification_curve(result.identification_loss))
    files.write_npz(os.path.join(out, "curves.npz"), methods=np.array(sweep.labels),
              seeds=np.array(sweep.seeds), **curves)
    final = metrics.final_return(result.metrics)
    kept = np.asarray(result.nonfinite_at) < 0  # runs that stayed finite (jcpl_jax.nonfinite)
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
        "final_return_mean": float(np.nanmean(final[kept])) if np.isfinite(final[kept]).any() else None,
        "auc_per_run": metrics.auc(curves["step"], curves["episode_return"]).tolist(),
        # runs whose Q left the bound its rewards allow (jcpl_jax.divergence), with the first env step
        "diverged": divergence.describe(result.diverged_at, sweep.labels, sweep.seeds),
        # runs whose losses, returns or parameters went NaN/Inf and trained on (jcpl_jax.nonfinite's
        # record mode), with the env step by which they did: every measure leaves them out
        "nonfinite": divergence.describe(result.nonfinite_at, sweep.labels, sweep.seeds),
        "timings_s": t,
        "env_steps_per_s_sweep": b.learn_iters * b.num_envs * runs / max(t["learn"], 1e-9),
        "gradient_updates_per_s_sweep": b.updates * runs / max(t["learn"], 1e-9),
    }
    files.write_json(os.path.join(out, "summary.json"), summary)
    return summary


def add_evaluation(out: str, evaluation, kept=None) -> dict:
    """Adds the zero-shot return per run (mean over eval contexts and episodes) to `summary.json`,
    and per context over the runs `kept` ([runs] bool; default all: `SweepResult.nonfinite_at < 0`)."""
    path = os.path.join(out, "summary.json")
    summary = files.read_json(path)
    returns = np.asarray(evaluation.returns)  # (runs, contexts, episodes)
    kept = np.ones(len(returns), bool) if kept is None else np.asarray(kept, bool)
    summary["eval_return_per_run"] = returns.mean((1, 2)).tolist()
    summary["eval_return_per_context"] = returns[kept].mean((0, 2)).tolist() if kept.any() else None
    files.write_json(path, summary)
    return summary
