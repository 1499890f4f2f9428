"""From files on disk to the paper's tables and figures, per env and across envs.

An env folder (as `python -m jcpl_jax.reproduce` writes it):

    <env dir>/train/          the sweep of every method: config.json, curves.npz, scores.npz, latents.npz
    <env dir>/references/     random.npz, default.npz (see `references`)
    <env dir>/summary.json    the measures (written by `env_report`)
    <env dir>/tables.md       Tables 1, 2 and 4 of the paper for this env (`tables`)
    <env dir>/figures/        violins, IQM bars, profiles, learning and loss curves, latents, Ant's
                              forward velocity per mass, return and own - swapped over a 2-feature
                              grid of contexts (PNG + PDF)
"""

from __future__ import annotations

import concurrent.futures
import os

import numpy as np

from jcpl_jax import files
from jcpl_jax.measures import interventions as interventions_lib
from jcpl_jax.measures import analysis, metrics, nonfinite, plots, references, scores_file, tables
from jcpl_jax.measures.tables import with_latents


def group_by_label(array: np.ndarray, labels: np.ndarray) -> dict[str, np.ndarray]:
    """Rows of `array` grouped by run label, in first-seen order."""
    labels = [str(l) for l in labels]
    return {l: array[[i for i, x in enumerate(labels) if x == l]] for l in dict.fromkeys(labels)}


def load_env(env_dir: str) -> dict:
    """The sweep's scores, latents and curves, grouped by method label; the runs that went
    non-finite in training (`nonfinite`) left out, and named in `nonfinite` (label -> seeds)."""
    train_dir = os.path.join(env_dir, "train")
    # DamagedFile naming a file it reads whose bytes changed since written
    files.verify(train_dir, ["config.json", "summary.json", "curves.npz", "scores.npz", "latents.npz"])
    files.verify(env_dir, [os.path.join("references", "random.npz"), os.path.join("references", "default.npz")])
    with np.load(os.path.join(train_dir, "scores.npz")) as f:
        scores = {k: f[k] for k in f.files}
        ant_mass = references.ant_mass(f)
    with np.load(os.path.join(train_dir, "latents.npz")) as f:
        latents = f["latents"]
        latent_steps = f["latent_steps"] if "latent_steps" in f.files else None  # older files have none
    with np.load(os.path.join(train_dir, "curves.npz")) as f:
        curves = {k: f[k] for k in f.files}
    dropped = nonfinite.left_out(train_dir)
    keep = nonfinite.kept_rows(scores["methods"], scores["seeds"], dropped)
    every_label = dict.fromkeys(str(l) for l in scores["methods"])
    scores = {k: v if k in scores_file.META else v[keep] for k, v in scores.items()}  # the rest is per run
    latents = latents[keep]
    latent_steps = None if latent_steps is None else latent_steps[keep]
    keep_curves = nonfinite.kept_rows(curves["methods"], curves["seeds"], dropped)
    curves = {k: v if k in ("step", "identification_step") else v[keep_curves] for k, v in curves.items()}
    labels = scores["methods"]
    return dict(
        nonfinite={l: dropped.get(l, []) for l in every_label},
        env=str(scores["env"]), contexts=scores["contexts"], interpolation=scores["interpolation"],
        context_set=scores_file.context_set(scores),
        ant_mass=ant_mass,
        train_steps=int(scores["train_steps"]), returns=group_by_label(scores["returns"], labels),
        **({"forward_velocity": group_by_label(scores["forward_velocity"], labels)}
           if "forward_velocity" in scores else {}),
        # condition -> label -> returns, where the evaluation ran the latent interventions
        interventions={c: group_by_label(scores[f"returns_{c}"] if c != "inferred" else scores["returns"], labels)
                       for c in interventions_lib.CONDITIONS} if "returns_own" in scores else None,
        latents=group_by_label(latents, labels), step=curves["step"],
        latent_steps=None if latent_steps is None else group_by_label(latent_steps, labels),
        curves={name: group_by_label(curves[name], curves["methods"]) for name in curves
                if name not in ("step", "methods", "seeds", "identification_step")},
    )


def _references(d: dict, env_dir: str) -> tuple[np.ndarray, np.ndarray]:
    """The random and default references' mean returns [C] of an env's grid."""
    rand = references.load(env_dir, d["env"], "random", d["contexts"], mass_mode=d["ant_mass"])
    default = references.load(env_dir, d["env"], "default", d["contexts"], d["train_steps"], d["ant_mass"])
    return rand, default


def _normalised(d: dict, env_dir: str, min_span_fraction: float = metrics.MIN_SPAN_FRACTION
                ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Normalised score matrices [N, C] per label, and the random and default means [C]."""
    rand, default = _references(d, env_dir)
    normalised = {l: metrics.normalise(metrics.score_matrix(r), rand, default, min_span_fraction)
                  for l, r in d["returns"].items()}
    return normalised, rand, default


def latent_mses(d: dict, protocol: str = "episode-end", targets=None, jobs: int = 1,
                pool=None) -> dict[str, np.ndarray]:
    """[seeds] random-forest MSE per label with a latent, under `protocol` (`analysis`); `targets`
    replaces the eval context values as the forest's targets (the authors' Pendulum mislabel);
    `jobs` processes (or the executor `pool`) fit the forests (the same numbers)."""
    y = d["contexts"] if targets is None else np.asarray(targets, np.float64)
    if protocol == "authors" and d["latent_steps"] is None:
        raise ValueError("these results hold no per-step latents (made before the authors' protocol existed): "
                         "re-evaluate with python -m jcpl_jax.evaluate")
    latents = d["latent_steps"] if protocol == "authors" else d["latents"]
    return analysis.latent_mse_by_label(with_latents(latents), y, protocol, jobs=jobs, pool=pool)  # it names a bad protocol


def iqm_measures(returns: dict[str, np.ndarray], rand: np.ndarray, default: np.ndarray, subsets: dict,
                 reps: int = 2000, min_span_fraction: float = metrics.MIN_SPAN_FRACTION) -> dict:
    """A summary's four IQM measures of label -> returns [seeds, contexts, episodes], each
    label -> subset -> (point, low, high): `iqm`, normalised, the paper's protocol (seeds x episodes
    as runs, stratified); `iqm_seed`, normalised per-seed means, whole agents resampled; `iqm_raw` and
    `iqm_raw_seed`, the same two of raw returns (every context kept: the verdicts without the references)."""
    return {k: _gather(f) for k, f in _submit_iqm_measures(None, returns, rand, default, subsets, reps,
                                                           min_span_fraction).items()}


def _submit_iqm_measures(pool, returns, rand, default, subsets, reps, min_span_fraction) -> dict:
    """`iqm_measures`' four bootstraps, one future of `pool` per measure and subset (each seeds its
    own draws: the same numbers in any process and however split; the pieces spread over the pool
    instead of one measure's three subsets waiting in one process); `pool` None: computed here, as
    done futures. Returns measure -> [futures], `_gather`ed into label -> subset -> (point, low, high)."""
    norm = lambda m: metrics.normalise(m, rand, default, min_span_fraction)
    runs = {l: metrics.score_matrix(r) for l, r in returns.items()}
    seeds = {l: metrics.seed_matrix(r) for l, r in returns.items()}
    calls = {"iqm": ({l: norm(m) for l, m in runs.items()}, "runs"),
             "iqm_seed": ({l: norm(m) for l, m in seeds.items()}, "agents"),
             "iqm_raw": (runs, "runs"), "iqm_raw_seed": (seeds, "agents")}
    return {k: [_submit(pool, metrics.iqm_intervals, scores, {name: mask}, reps=reps, resample=resample)
                for name, mask in subsets.items()] for k, (scores, resample) in calls.items()}


def _gather(futures) -> dict:
    """label -> subset -> interval, from the per-subset futures of one measure (in their order)."""
    out: dict[str, dict] = {}
    for future in futures:
        for label, by_subset in future.result().items():
            out.setdefault(label, {}).update(by_subset)
    return out


PROFILE_TAUS = np.linspace(-0.5, 1.5, 41)  # the normalised-score thresholds of the profiles figure


def _profile(normalised: dict, reps: int) -> dict:
    """The performance profiles (`metrics.performance_profiles`) as a summary's JSON: the taus and,
    per label, the fraction of scores above each with its 95% band."""
    curves, bands = metrics.performance_profiles(normalised, PROFILE_TAUS, reps=reps)
    return {"taus": PROFILE_TAUS.tolist(),
            "labels": {l: {"fraction": curves[l].tolist(), "low": bands[l][0].tolist(), "high": bands[l][1].tolist()}
                       for l in curves}}


def _submit(pool, fn, *args, **kwargs) -> concurrent.futures.Future:
    """`pool.submit(fn, ...)`, or without a pool `fn(...)` called here, as a done future."""
    if pool is not None:
        return pool.submit(fn, *args, **kwargs)
    future = concurrent.futures.Future()
    future.set_result(fn(*args, **kwargs))
    return future


def env_report(env_dir: str, reps: int = 2000, figures: bool = True,
               min_span_fraction: float = metrics.MIN_SPAN_FRACTION, latent_protocol: str = "episode-end",
               jobs: int = 1) -> dict:
    """Computes every measure of one env, writes summary.json, tables.md and the figures. `jobs` > 1:
    that many processes share the work (the bootstraps, the random forests, then the figures; the
    same numbers and files as one process)."""
    with analysis.process_pool(jobs) as pool:
        return _env_report(env_dir, reps, figures, min_span_fraction, latent_protocol, pool)


def _env_report(env_dir: str, reps: int, figures: bool, min_span_fraction: float, latent_protocol: str,
                pool) -> dict:
    d = load_env(env_dir)
    files.drop_manifest(env_dir)  # rewritten below; its workers read the folder meanwhile
    env, contexts, interp = d["env"], d["contexts"], d["interpolation"].astype(bool)
    rand, default = _references(d, env_dir)
    subsets = metrics.subset_masks(interp)
    iqm = _submit_iqm_measures(pool, d["returns"], rand, default, subsets, reps, min_span_fraction)  # first: the longest
    # the profiles' bootstrap beside them, not after them in the figures' round (the next longest)
    profile = _submit(pool, _profile, _normalised(d, env_dir, min_span_fraction)[0], reps)
    auc = {l: metrics.auc(d["step"], r) for l, r in d["curves"]["episode_return"].items()}
    mse = latent_mses(d, latent_protocol, pool=pool)
    train_summary = files.read_json(os.path.join(env_dir, "train", "summary.json"))
    diverged = train_summary.get("diverged", [])
    summary = {
        "env": env,
        "contexts": contexts.tolist(),
        "interpolation": interp.tolist(),
        "degenerate_contexts": contexts[metrics.degenerate(rand, default, min_span_fraction)].tolist(),
        "normalisation": {"return_scale": metrics.return_scale(rand, default), "min_span_fraction": min_span_fraction},
        "random_mean": rand.tolist(),
        "default_mean": default.tolist(),
        **{k: _gather(f) for k, f in iqm.items()},
        "performance_profile": profile.result(),
        "seed_level_resampling": "agents",
        "auc": {l: {"mean": metrics.finite_mean(a), "per_seed": a.tolist()} for l, a in auc.items()},
        "latent_mse": {l: {"mean": float(np.mean(m)), "per_seed": m.tolist()} for l, m in mse.items()},
        "latent_protocol": latent_protocol,
        "raw_return_mean": {l: r.mean((0, 2)).tolist() for l, r in d["returns"].items()},
        "seeds": {l: int(r.shape[0]) for l, r in d["returns"].items()},
        "episodes": int(next(iter(d["returns"].values())).shape[2]),
        "diverged": {l: sorted(x["seed"] for x in diverged if x["method"] == l) for l in d["returns"]},
        "nonfinite": d["nonfinite"],  # label -> seeds left out of every measure (`nonfinite`)
        "bootstrap_reps": reps,
    }
    if "forward_velocity" in d:
        summary["forward_velocity_mean"] = {l: v.mean((0, 2)).tolist() for l, v in d["forward_velocity"].items()}
    if d["interventions"] is not None:
        summary["interventions"] = interventions_measures(d, reps)
    files.write_json(os.path.join(env_dir, "summary.json"), summary)
    files.atomic_write(os.path.join(env_dir, "tables.md"), (tables.tables([summary]) + "\n").encode())
    if figures:
        summary["figures"] = make_figures(env_dir, d=d, summary=summary, pool=pool)
        files.write_json(os.path.join(env_dir, "summary.json"), summary)
    files.write_manifest(env_dir)
    return summary


def interventions_measures(d: dict, reps: int = 2000) -> dict:
    """`interventions.measures` of the labels with a latent, from `load_env`'s dict."""
    returns = {c: with_latents(r) for c, r in d["interventions"].items()}
    return interventions_lib.measures(returns, with_latents(d["latents"]), d["contexts"], reps)


def run_interventions(run_dir: str, reps: int = 2000) -> dict:
    """The intervention measures of one run folder whose scores hold them (`evaluate --interventions`):
    added to its summary.json (`interventions`) and drawn into figures/interventions.{png,pdf};
    returns them (label -> measures; empty where no run has a latent)."""
    with np.load(os.path.join(run_dir, "scores.npz")) as f:
        scores = {k: f[k] for k in f.files}
    with np.load(os.path.join(run_dir, "latents.npz")) as f:
        latents = f["latents"]
    labels = scores["methods"]
    d = {"env": str(scores["env"]), "contexts": scores["contexts"], "interpolation": scores["interpolation"],
         "context_set": scores_file.context_set(scores), "latents": group_by_label(latents, labels),
         "interventions": {c: group_by_label(scores["returns" if c == "inferred" else f"returns_{c}"], labels)
                           for c in interventions_lib.CONDITIONS}}
    measured = interventions_measures(d, reps)
    path = os.path.join(run_dir, "summary.json")
    summary = files.read_json(path)
    summary["interventions"] = measured
    files.write_json(path, summary)
    if measured:
        plots.save(_fig_interventions(d, summary, run_dir), os.path.join(run_dir, "figures", "interventions"))
    return measured


# ---- the paper's figures: name -> function(d, summary, env_dir) -> Figure or None --------------

def _fig_violins(d, summary, env_dir):
    return plots.violins(d["returns"], d["context_set"], d["contexts"], d["interpolation"])


def _fig_iqm(d, summary, env_dir):
    return plots.iqm_bars(summary["iqm"], d["env"])


def _fig_profiles(d, summary, env_dir):
    profile = summary.get("performance_profile")
    if profile is None:  # a summary written before it held the profiles
        fraction = summary.get("normalisation", {}).get("min_span_fraction", metrics.MIN_SPAN_FRACTION)
        profile = _profile(_normalised(d, env_dir, fraction)[0], summary.get("bootstrap_reps", 2000))
    labels = profile["labels"]
    return plots.profiles(np.asarray(profile["taus"]), {l: np.asarray(v["fraction"]) for l, v in labels.items()},
                          {l: np.asarray([v["low"], v["high"]]) for l, v in labels.items()}, d["env"])


def _fig_learning_curves(d, summary, env_dir):
    return plots.learning_curves(d["step"], d["curves"]["episode_return"], d["env"])


def _fig_losses(d, summary, env_dir):
    losses = {l: {n: d["curves"][n][l] for n in ("critic_loss", "actor_loss")} for l in d["curves"]["critic_loss"]}
    return plots.loss_curves(d["step"], losses, d["env"])


def _fig_latents(d, summary, env_dir):
    latents = with_latents(d["latents"])
    return plots.latent_scatter(latents, d["contexts"], d["context_set"]) if latents else None


def _fig_velocity(d, summary, env_dir):  # Ant's: do the agents walk, and how fast at each mass?
    if "forward_velocity" not in d:
        return None
    return plots.per_context(d["forward_velocity"], d["context_set"], d["contexts"], d["interpolation"],
                             "forward velocity of the torso (m/s, zero-shot)", "forward velocity")


def _fig_interventions(d, summary, env_dir):  # does the policy act on what the latent carries?
    if not summary.get("interventions"):
        return None
    returns = {c: with_latents(r) for c, r in d["interventions"].items()}
    return plots.interventions(returns, d["context_set"], d["contexts"], d["interpolation"])


def _fig_heatmap(d, summary, env_dir):  # two context features: return over their grid
    if plots.grid_axes(d["contexts"]) is None:
        return None
    iqm = {l: metrics.reference_iqm(r) for l, r in d["returns"].items()}  # [C] IQM over agents of their means
    return plots.heatmap(iqm, d["context_set"], d["contexts"], d["interpolation"],
                         "zero-shot return (IQM over agents of their mean)")


def _fig_heatmap_interventions(d, summary, env_dir):  # ... and own - swapped over it
    if plots.grid_axes(d["contexts"]) is None or not summary.get("interventions"):
        return None
    own, swapped = (with_latents(d["interventions"][c]) for c in ("own", "swapped"))
    gap = {l: (np.asarray(own[l], np.float64) - swapped[l]).mean((0, 2)) for l in own}  # [C] mean over agents
    return plots.heatmap(gap, d["context_set"], d["contexts"], d["interpolation"],
                         "own - swapped latent: return (mean over agents)", centre=True)


FIGURES = {"violins": _fig_violins, "iqm": _fig_iqm, "profiles": _fig_profiles,
           "learning_curves": _fig_learning_curves, "losses": _fig_losses, "latents": _fig_latents,
           "velocity": _fig_velocity, "interventions": _fig_interventions, "heatmap": _fig_heatmap,
           "heatmap_interventions": _fig_heatmap_interventions}


def make_figures(env_dir: str, names=tuple(FIGURES), d: dict | None = None, summary: dict | None = None,
                 pool=None) -> list[str]:
    """Draws the figures `names` of one env into <env dir>/figures; returns the files written
    (`pool`: an executor to draw them in at once, each process reading the env's files itself)."""
    summary = files.read_json(os.path.join(env_dir, "summary.json")) if summary is None else summary
    if pool is not None:
        return [f for future in [pool.submit(_draw, env_dir, name, None, summary) for name in names]
                for f in future.result()]
    d = load_env(env_dir) if d is None else d
    return [f for name in names for f in _draw(env_dir, name, d, summary)]


def _draw(env_dir: str, name: str, d: dict | None, summary: dict) -> list[str]:
    """The files of figure `name` (none where the env has no such figure)."""
    fig = FIGURES[name](load_env(env_dir) if d is None else d, summary, env_dir)
    return [] if fig is None else plots.save(fig, os.path.join(env_dir, "figures", name))
