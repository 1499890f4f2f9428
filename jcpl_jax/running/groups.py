"""Seed groups: a grid run as independent groups of seeds (`reproduce --first-seed F --seeds S`,
each group's folder complete on its own), pooled into one results folder whose measures cover
every group's agents, so that an experiment accumulates over several GPU jobs.

    <group>/<env>/train/{scores,latents,curves}.npz, references/random.npz   (each group's)
 -> <out>/<env>/train/..., references/..., summary.json, tables.md, figures/  (pooled)
"""

from __future__ import annotations

import os

import numpy as np

from jcpl_jax import files
from jcpl_jax.measures import scores_file
from jcpl_jax.running import grid, run_folder

META = scores_file.META  # one value per file
CURVE_AXES = ("step", "identification_step")  # the curves' shared x axes


def _pooled(paths: list[str], shared: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The npz files `paths` as one: their `shared` arrays (equal in every file: raises ValueError
    naming the first that differs) and every other array, one row per run, concatenated."""
    loaded = []
    for p in paths:
        with np.load(p) as f:
            loaded.append(scores_file.with_feature({k: f[k] for k in f.files}))
    first = loaded[0]
    for p, d in zip(paths[1:], loaded[1:]):
        if set(d) != set(first):
            raise ValueError(f"{p} holds other arrays than {paths[0]}: {sorted(set(d) ^ set(first))}")
        for k in shared:
            if k in first and not np.array_equal(d[k], first[k]):
                raise ValueError(f"{p} and {paths[0]} differ in {k!r}: they are not groups of one experiment")
    return {k: first[k] if k in shared else np.concatenate([d[k] for d in loaded]) for k in first}


def pool_env(groups: list[str], out: str, env: str) -> str:
    """Pools env `env` of every group folder into <out>/<env> (training files, scores, latents,
    curves and the random reference); returns the env folder. Raises ValueError where the groups
    are not groups of one experiment (other contexts, budget, or a (method, seed) run twice)."""
    dirs = [os.path.join(g, env) for g in groups]
    for d in dirs:
        if run_folder.get_status(os.path.join(d, "train")) != "finished":
            raise ValueError(f"{d}/train has not finished training: finish that group first")
    env_dir = os.path.join(out, env)
    train = os.path.join(env_dir, "train")
    os.makedirs(train, exist_ok=True)
    for folder in (env_dir, train):  # pooled again (a group added): its files are rewritten below
        files.drop_manifest(folder)
    os.makedirs(os.path.join(env_dir, "references"), exist_ok=True)
    scores = _pooled([os.path.join(d, "train", "scores.npz") for d in dirs], META)
    runs = list(zip(scores["methods"].astype(str), scores["seeds"].tolist()))
    if len(set(runs)) != len(runs):
        twice = sorted({r for r in runs if runs.count(r) > 1})
        raise ValueError(f"the groups hold the same runs more than once: {twice[:5]} (give each group its own "
                         f"--first-seed)")
    files.write_npz(os.path.join(train, "scores.npz"), **scores)
    files.write_npz(os.path.join(train, "latents.npz"),
                    **_pooled([os.path.join(d, "train", "latents.npz") for d in dirs], META))
    files.write_npz(os.path.join(train, "curves.npz"),
                    **_pooled([os.path.join(d, "train", "curves.npz") for d in dirs], CURVE_AXES))
    files.write_npz(os.path.join(env_dir, "references", "random.npz"),
                    **_pooled([os.path.join(d, "references", "random.npz") for d in dirs], META))
    summaries = [files.read_json(os.path.join(d, "train", "summary.json")) for d in dirs]
    configs = [files.read_json(os.path.join(d, "train", "config.json")) for d in dirs]
    files.write_json(os.path.join(train, "config.json"),
                     {**configs[0], "labels": [l for c in configs for l in c["labels"]],
                      "seeds": [s for c in configs for s in c["seeds"]], "groups": groups})
    files.write_json(os.path.join(train, "summary.json"),
                     {"env": env, "groups": groups, "seeds": [s for c in configs for s in c["seeds"]],
                      "diverged": [r for s in summaries for r in s.get("diverged", [])],
                      "nonfinite": [r for s in summaries for r in s.get("nonfinite", [])]})
    run_folder.set_status(train, "finished")
    files.write_manifest(train)
    return env_dir


def merge(groups: list[str], out: str, envs: list[str] | None = None, reps: int = 2000,
          latent_protocol: str = "episode-end", jobs: int = 1) -> list[dict]:
    """Pools every env the groups all hold (or `envs`) into `out` and computes its measures, tables
    and figures there (`grid.measures`); writes <out>/summary.md. Returns each env's summary."""
    if not groups:
        raise ValueError("no group folders to merge")
    held = [{e for e in os.listdir(g) if os.path.exists(os.path.join(g, e, "train", "scores.npz"))}
            if os.path.isdir(g) else set() for g in groups]
    common = sorted(set.intersection(*held))
    envs = common if envs is None else list(envs)
    missing = [(g, e) for e in envs for g, h in zip(groups, held) if e not in h]
    if not envs or missing:
        raise ValueError(f"no env is held by every group ({', '.join(groups)})" if not envs else
                         f"{missing[0][0]} holds no finished {missing[0][1]}")
    summaries = [grid.measures(pool_env(groups, out, env), reps, latent_protocol, jobs)[0] for env in envs]
    grid.write_overview(out, summaries, {}, 0.0)
    return summaries
