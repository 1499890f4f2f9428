"""The `random` and `default` references that normalise zero-shot scores, on disk per env.

    <env dir>/references/random.npz    uniform random actions (the `random` rows of evaluation.evaluate_sweep, or evaluation.evaluate_random)
    <env dir>/references/default.npz   the `default` agent: trained on the default context only

Both are `scores.npz` files written by the same evaluation code as every method's scores.
`load` refuses a missing reference (naming the command that makes it) and a stale one: a
different env, other eval contexts, or, for `default`, a different training budget.
"""

from __future__ import annotations

import os
import shutil

import numpy as np

from jcpl_jax.measures import metrics

def path(env_dir: str, kind: str) -> str:
    return os.path.join(env_dir, "references", f"{kind}.npz")


def command(env: str, kind: str) -> str:
    if kind == "random":
        return f"python -m jcpl_jax.evaluate --random --env {env} --out <dir>  (or python -m jcpl_jax.reproduce --envs {env})"
    return (f"python -m jcpl_jax.train --env {env} --method default --seeds 10  "
            f"(or python -m jcpl_jax.reproduce --envs {env})")


def save(env_dir: str, kind: str, scores_file: str, rows: np.ndarray | None = None) -> None:
    """Stores a reference: the whole `scores_file`, or only its runs `rows` (bool mask)."""
    os.makedirs(os.path.dirname(path(env_dir, kind)), exist_ok=True)
    if rows is None:
        shutil.copyfile(scores_file, path(env_dir, kind) + ".tmp")
        os.replace(path(env_dir, kind) + ".tmp", path(env_dir, kind))
        return
    from jcpl_jax import files

    with np.load(scores_file) as f:
        data = {k: f[k] for k in f.files}
    for key in ("returns", "lengths", "methods", "seeds"):
        data[key] = data[key][rows]
    files.write_npz(path(env_dir, kind), **data)


def ant_mass(npz) -> str:
    """The Ant torso-mass mode a scores file was made with (files older than the option: absolute)."""
    return str(npz["ant_mass"]) if "ant_mass" in npz.files else "absolute"


def load(env_dir: str, env: str, kind: str, contexts: np.ndarray, train_steps: int | None = None,
         mass_mode: str | None = None, aggregate=metrics.reference_mean) -> np.ndarray:
    """[C] per eval context, `aggregate` of reference `kind`'s returns [seeds, C, episodes] (the
    mean; `metrics.reference_iqm` for the anchored scores); raises ValueError if missing or stale
    (another env, other contexts, for `default` another budget, or another `--ant-mass`)."""
    p = path(env_dir, kind)
    if not os.path.exists(p):
        raise ValueError(f"{env}: the `{kind}` reference is missing ({p}); make it with: {command(env, kind)}")
    with np.load(p) as f:
        ref_env, ref_contexts, steps = str(f["env"]), f["contexts"], int(f["train_steps"])
        returns, ref_mass = f["returns"], ant_mass(f)
    if ref_env != env:
        raise ValueError(f"{p} is the `{kind}` reference of {ref_env}, not {env}")
    if ref_contexts.shape != np.shape(contexts) or not np.allclose(ref_contexts, contexts):
        raise ValueError(f"{p} was evaluated on other contexts ({ref_contexts.tolist()}) than the scores "
                         f"({np.asarray(contexts).tolist()}): remake it with: {command(env, kind)}")
    if mass_mode is not None and env.startswith("ant") and ref_mass != mass_mode:
        raise ValueError(f"{p} was made with --ant-mass {ref_mass}, the scores with {mass_mode}: "
                         f"remake it with: {command(env, kind)}")
    if kind == "default" and train_steps is not None and steps != train_steps:
        raise ValueError(f"{p} was trained for {steps} env steps, the scores for {train_steps}: "
                         f"remake it with: {command(env, kind)}")
    return aggregate(returns)
