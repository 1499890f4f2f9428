"""What a scores.npz (or latents.npz) of `evaluate_runs.write_scores` holds besides its runs' rows,
and the context set it was evaluated on."""

from __future__ import annotations

import numpy as np

from jcpl_jax import envs
from jcpl_jax.envs import features

# the entries of a scores.npz (evaluate_runs.write_scores) that describe the file, not one run each
META = ("env", "contexts", "interpolation", "episodes", "train_steps", "ant_mass", "feature", "train_contexts")


def with_feature(scores: dict) -> dict:
    """`scores` (a scores or latents file's arrays) with the context feature recorded: a file
    written before runs could vary another feature than the paper's varied the paper's."""
    if "feature" in scores or "env" not in scores:
        return scores
    cs = envs.contexts_of(str(scores["env"]))
    return {**scores, "feature": np.array(cs.feature), "train_contexts": np.asarray(cs.train, np.float32)}


def context_set(scores: dict):
    """The `ContextSet` a scores file was evaluated on: its env's paper set, or (a run that varied
    another feature, `--context-features`) that feature's, rebuilt from the file."""
    env = str(scores["env"])
    if "feature" not in scores or str(scores["feature"]) == envs.contexts_of(env).feature:
        return envs.contexts_of(env)
    train, eval_ = ([float(v) for v in np.ravel(scores[k])] for k in ("train_contexts", "contexts"))
    return features.context_sets(env, str(scores["feature"]).split(","), train, eval_)
