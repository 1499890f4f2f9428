"""experiments/reproduce.py end to end on a tiny budget: every promised file and figure."""

import importlib.util
import json
import os
import sys
import time

import PIL.Image
import matplotlib.image
import numpy as np
import pytest

from jcpl_jax.algorithm import evaluation
from jcpl_jax.measures import metrics

# its grids train 10 runs of 2100 steps: their programs compile at XLA's level 1 (tests/conftest.py)
pytestmark = pytest.mark.optimised

HERE = os.path.dirname(__file__)
TINY = ["--seeds", "2", "--steps", "2100", "--learning-starts", "500", "--episodes", "3",
        "--hidden-sizes", "32", "32", "--batch-size", "32", "--log-every", "250", "--bootstrap-reps", "200"]
FIGURES = ["violins", "iqm", "profiles", "learning_curves", "losses", "latents", "interventions"]


def _experiment(name: str):
    """experiments/<name>.py as a module."""
    spec = importlib.util.spec_from_file_location(name, os.path.join(HERE, "..", "experiments", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    assert _experiment("reproduce").main(["--envs", "pendulum", "--out", str(out)] + TINY) == 0
    return out


def test_every_file_is_written(grid):
    env = grid / "pendulum"
    for name in ("summary.json", "tables.md", "references/random.npz", "references/default.npz",
                 "train/config.json", "train/curves.npz", "train/scores.npz", "train/latents.npz",
                 "train/summary.json", "train/status"):
        assert (env / name).is_file(), name
    assert (grid / "summary.md").is_file() and (grid / "timings.json").is_file()
    assert (env / "train" / "status").read_text().splitlines()[0] == "finished"
    summary = json.load(open(env / "summary.json"))
    kept = len(summary["contexts"]) - len(summary["degenerate_contexts"])
    for method in ("hidden", "explicit", "predictive", "jcpl", "default"):
        for subset in ("interpolation", "extrapolation", "all"):
            # raw returns (every context) always; normalised ones (the paper's CI and the seed-level
            # one) wherever the references leave a context of the subset
            keys = ("iqm_raw", "iqm_raw_seed") + (("iqm", "iqm_seed") if subset in summary["iqm"][method] else ())
            for key in keys:
                point, lo, hi = summary[key][method][subset]
                assert lo <= point <= hi
        assert ("all" in summary["iqm"][method]) == (kept > 0)
        assert np.isfinite(summary["auc"][method]["mean"])
        assert summary["diverged"][method] == []
    assert summary["normalisation"]["min_span_fraction"] == 0.05
    assert set(summary["latent_mse"]) == {"predictive", "jcpl"}
    tables = (env / "tables.md").read_text()
    for title in ("**Table 1.**", "**Table 2.**", "**Table 2 (seed level).**", "**Table 2 (raw returns).**",
                  "**Table 2 (raw returns, seed level).**", "**Table 4.**"):
        assert title in tables
    scores = np.load(env / "train" / "scores.npz")
    assert scores["returns"].shape == (10, 10, 3)  # 5 methods x 2 seeds, 10 eval contexts, 3 episodes
    # the interventions, on by default: every run again under each held latent, measured for the latent methods
    for condition in evaluation.INTERVENTIONS:
        assert scores[f"returns_{condition}"].shape == (10, 10, 3)
    hidden = scores["methods"] == "hidden"
    np.testing.assert_array_equal(scores["returns_swapped"][hidden], scores["returns_own"][hidden])
    assert set(summary["interventions"]) == {"predictive", "jcpl"}
    assert "**Latent interventions.**" in tables


def test_the_final_checkpoint_written_behind_the_evaluation_is_on_disk_and_restores(grid):
    from jcpl_jax.running import restore
    from jcpl_jax.running.checkpoint import Checkpointer

    train = grid / "pendulum" / "train"
    trainer, sweep, _ = restore.load_run(str(train))
    checkpointer = Checkpointer(str(train / "checkpoint"))
    assert checkpointer.latest_step() == trainer.budget.learn_iters
    assert not [p for p in (train / "checkpoint").iterdir() if "tmp" in p.name]  # no write left unfinished
    resumed = restore.restore_checkpoint(trainer, sweep, checkpointer)
    assert resumed.learn_iters_done == trainer.budget.learn_iters



def test_the_timeline_says_what_ran_when(grid):
    """<out>/timeline.{json,png}: the env's stages in order, each program it built with where it came
    from, and its learning chunks inside its training, covering the learning budget. (Before the
    rerun test, which skips the finished env and writes a timeline of what it did instead.)"""
    spans = json.load(open(grid / "timeline.json"))
    by = {}
    for s in spans:
        assert 0 <= s["start"] <= s["end"], s
        by.setdefault(s["what"], []).append(s)
    (prepare,), (train,), (evaluate,) = by["pendulum: prepare"], by["pendulum: train"], by["pendulum: evaluate"]
    (measures,) = by.get("pendulum: measures", []) + by.get("pendulum: measures (worker)", [])
    assert prepare["end"] <= train["start"] < train["end"] <= evaluate["start"] < evaluate["end"] <= measures["start"]
    for program in ("init", "warmup", "learn_chunk", "evaluate"):
        (built,) = by[f"pendulum: {program} program"]
        assert built["source"] in ("compiled", "program cache") and built["start"] >= prepare["start"]
    chunks = by["pendulum: learning chunk"]
    assert all(train["start"] <= c["start"] and c["end"] <= train["end"] for c in chunks)
    assert sum(c["env_steps"] for c in chunks) == 2100 - 500  # TINY's steps after its learning starts
    image = matplotlib.image.imread(grid / "timeline.png")
    assert image.shape[0] > 100 and image.std() > 0.05

def test_figures_are_non_empty_images(grid):
    for name in FIGURES:
        png = grid / "pendulum" / "figures" / f"{name}.png"
        pdf = png.with_suffix(".pdf")
        image = matplotlib.image.imread(str(png))
        assert image.shape[0] > 200 and image.shape[1] > 200, name
        assert image[..., :3].std() > 0.05, f"{name} is blank"
        assert pdf.stat().st_size > 5000, name
        assert PIL.Image.open(png).mode == "P", f"{name}: a palette PNG keeps results folders small"


def test_ant_draws_its_forward_velocity_per_mass_and_a_classic_env_does_not():
    """The velocity figure of the committed H100 grid's Ant: one line per method over the 11
    masses, each point the mean over agents of their mean forward velocity (`summary.json`'s
    `forward_velocity_mean`); a classic env has no velocity and draws none (pendulum's figures:
    `test_figures_are_non_empty_images`)."""
    from jcpl_jax.measures import report
    from jcpl_jax import files

    committed = os.path.join(HERE, "..", "results", "paper")
    d = report.load_env(os.path.join(committed, "ant"))
    fig = report.FIGURES["velocity"](d, {}, "")
    lines = {line.get_label(): line.get_ydata() for line in fig.axes[0].get_lines()}
    assert list(lines) == ["hidden", "explicit", "predictive", "jcpl", "default"]
    means = files.read_json(os.path.join(committed, "ant", "summary.json"))["forward_velocity_mean"]
    for label, y in lines.items():
        assert len(y) == 11
        np.testing.assert_allclose(y, means[label], rtol=1e-6, err_msg=label)
    assert report.FIGURES["velocity"](report.load_env(os.path.join(committed, "pendulum")), {}, "") is None


def test_rerun_skips_finished_parts(grid):
    before = os.stat(grid / "pendulum" / "train" / "scores.npz").st_mtime_ns
    assert _experiment("reproduce").main(["--envs", "pendulum", "--out", str(grid)] + TINY) == 0
    assert os.stat(grid / "pendulum" / "train" / "scores.npz").st_mtime_ns == before
    timings = json.load(open(grid / "timings.json"))
    assert "pendulum: train" not in timings


def test_a_different_config_is_not_silently_reused(grid, capsys):
    code = _experiment("reproduce").main(["--envs", "pendulum", "--out", str(grid)] + TINY[:-2] + ["--bootstrap-reps", "200",
                                                                                     "--tau", "0.01"])
    assert code == 2 and "was made with another config (sac)" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["table1", "table2", "table4", "claims", "interventions"] +
                         [n for n in FIGURES if n != "interventions"] + ["velocity"])
def test_each_table_and_figure_of_the_paper_script_runs_from_disk(grid, name, capsys):
    paper_script = _experiment("paper")
    assert paper_script.main([name, "--results", str(grid), "--envs", "pendulum"]) == 0
    out, err = capsys.readouterr()
    if name.startswith("table"):
        assert out.startswith("**Table") and "| pendulum |" in out
    elif name in ("claims", "interventions"):
        assert ("| pendulum: " if name == "claims" else "| pendulum |") in out and ("**reproduced**" in out or "**inconclusive**" in out or
                                          "**contradicted**" in out or name == "interventions")
    elif name == "velocity":  # Ant's figure: test_ant_draws_its_forward_velocity_per_mass_...
        assert out == "" and "pendulum: no velocity figure" in err
    else:
        paths = out.split()
        assert paths and all(os.path.getsize(p) > 1000 for p in paths)


def _run_script(script, argv, monkeypatch, capsys) -> str:
    import runpy
    import sys

    monkeypatch.setattr(sys, "argv", [script] + argv)
    with pytest.raises(SystemExit) as exit_info:  # the script ends with sys.exit(main())
        runpy.run_path(os.path.join(HERE, "..", "experiments", script), run_name="__main__")
    assert exit_info.value.code == 0
    return capsys.readouterr().out


def test_replicate_cis_flag_a_replicate_outside_the_intervals(grid, tmp_path, monkeypatch, capsys):
    import shutil

    other = tmp_path / "replicate"
    shutil.copytree(grid, other)
    path = other / "pendulum" / "train" / "scores.npz"
    scores = dict(np.load(path))
    scores["returns"] = np.where((scores["methods"] == "jcpl")[:, None, None], scores["returns"] + 1e4,
                                 scores["returns"])  # the replicate's jcpl far above every interval of the grid
    np.savez(path, **scores)
    (other / "pendulum" / "train" / "manifest.json").unlink()  # a replicate of its own, not a damaged copy
    out = _run_script("replicate_cis.py", [str(grid), str(other)], monkeypatch, capsys)
    assert out.count("| pendulum |") == 5 and "**out**" in out
    jcpl = [line for line in out.splitlines() if line.startswith("| pendulum | jcpl |")][0]
    assert "**out**" in jcpl and not any("**out**" in line for line in out.splitlines()
                                         if line.startswith("| pendulum | hidden |"))


def test_ci_widths_on_all_seeds_are_the_summarys_and_one_seed_has_none(grid, monkeypatch, capsys):
    import runpy
    import sys

    out = _run_script("ci_widths.py", [str(grid), "--seeds", "1", "2", "--bootstrap-reps", "200"], monkeypatch, capsys)
    summary = json.load(open(grid / "pendulum" / "summary.json"))
    normalised, raw = out.split("Seed-level IQM of raw returns")  # the two width tables, in this order
    for key, table in (("iqm_seed", normalised), ("iqm_raw_seed", raw.split("| claim |")[0])):
        rows = {line.split(" | ")[1]: line for line in table.splitlines() if line.startswith("| pendulum | ")}
        assert sorted(rows) == sorted(summary[key]), key
        for method, line in rows.items():
            one, two = line.split(" | ")[2:4]
            assert one.endswith("(0.000)")  # one agent: every resample is that agent
            point, lo, hi = summary[key][method]["all"]  # the grid's own measure on its 2 seeds
            assert two.startswith(f"{point:.3f} [{lo:.3f}, {hi:.3f}]"), (key, method)
    from jcpl_jax.measures import claims

    # each claim's verdict at 2 seeds (all of the grid's agents) is claims.env_claims' own
    whole = {r["claim"]: r for r in claims.env_claims("pendulum", str(grid / "pendulum"), reps=200)}
    table = {line.split(" | ")[0][2:]: line.split(" | ") for line in out.splitlines() if line.startswith("| pendulum: ")}
    assert sorted(table) == sorted(whole)
    for claim, cells in table.items():
        assert cells[2].startswith(f"{whole[claim]['verdict']} ("), claim
    monkeypatch.setattr(sys, "argv", ["ci_widths.py", str(grid), "--seeds", "10"])
    with pytest.raises(SystemExit, match="has 2 seeds per method, fewer than 10"):
        runpy.run_path(os.path.join(HERE, "..", "experiments", "ci_widths.py"), run_name="__main__")


def test_budget_table_sets_each_methods_two_budgets_side_by_side(grid, tmp_path, monkeypatch, capsys):
    import runpy
    import sys

    out = _run_script("budget_table.py", ["--base", str(grid), "--results", str(grid), "--names", "a", "b",
                                          "--envs", "pendulum"], monkeypatch, capsys)
    summary = json.load(open(grid / "pendulum" / "summary.json"))
    rows = {line.split(" | ")[1]: line.split(" | ")[2:] for line in out.splitlines() if line.startswith("| pendulum | ")}
    assert sorted(rows) == sorted(summary["iqm_seed"]) and "| a: normalised |" in out and "| b: normalised |" in out
    for method, cells in rows.items():
        point, lo, hi = summary["iqm_seed"][method]["all"]
        raw = summary["iqm_raw_seed"][method]["all"]
        assert cells[0] == cells[3] == f"{point:.3f} [{lo:.3f}, {hi:.3f}]"  # the same grid on both sides
        assert cells[1] == f"{raw[0]:.1f}" and cells[4] == f"{raw[0]:.1f} [{raw[1]:.1f}, {raw[2]:.1f}]"
        assert cells[6].rstrip(" |") == f"0/{summary['seeds'][method]}"
    monkeypatch.setattr(sys, "argv", ["budget_table.py", "--base", str(tmp_path), "--results", str(grid),
                                      "--envs", "pendulum"])
    with pytest.raises(SystemExit):
        runpy.run_path(os.path.join(HERE, "..", "experiments", "budget_table.py"), run_name="__main__")
    assert f"no results for pendulum under {tmp_path}" in capsys.readouterr().err


def test_remeasure_recomputes_the_summaries_and_keeps_the_figures(grid, tmp_path, monkeypatch, capsys):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(grid, copy)
    path = copy / "pendulum" / "summary.json"
    before = json.loads(path.read_text())
    stale = {**before, "iqm_seed": {}, "iqm_raw_seed": {}}  # as if an older version had measured it
    path.write_text(json.dumps(stale))
    (copy / "summary.md").write_text("stale")
    out = _run_script("remeasure.py", [str(copy)], monkeypatch, capsys)
    assert out.strip() == f"{copy}: pendulum"
    after = json.loads(path.read_text())
    assert after["iqm_seed"] == before["iqm_seed"] and after["seed_level_resampling"] == "agents"
    assert [os.path.basename(f) for f in after["figures"]] == [os.path.basename(f) for f in before["figures"]]
    assert all(f.startswith(str(copy)) and os.path.exists(f) for f in after["figures"])
    assert "| pendulum |" in (copy / "summary.md").read_text()


def test_measures_in_a_pool_of_processes_are_those_of_one_process(grid, tmp_path):
    """`env_report(jobs=2)` (the bootstraps, forests and figures shared by two processes) writes
    the summary and figures of the grid's own measures (one process on this 2-core machine)."""
    import shutil

    from jcpl_jax.measures import report

    env = tmp_path / "pendulum"
    shutil.copytree(grid / "pendulum", env)
    shutil.rmtree(env / "figures")
    summary = json.loads(json.dumps(report.env_report(str(env), reps=200, jobs=2)))  # as on disk
    before = json.loads((grid / "pendulum" / "summary.json").read_text())
    assert {k: v for k, v in summary.items() if k != "figures"} == {k: v for k, v in before.items() if k != "figures"}
    assert [os.path.relpath(f, env) for f in summary["figures"]] == [os.path.relpath(f, grid / "pendulum")
                                                                     for f in before["figures"]]
    for name in FIGURES:
        np.testing.assert_array_equal(matplotlib.image.imread(str(env / "figures" / f"{name}.png")),
                                      matplotlib.image.imread(str(grid / "pendulum" / "figures" / f"{name}.png")))


def test_the_summary_holds_the_performance_profiles_and_an_older_summary_draws_the_same_figure(grid, tmp_path):
    """The profiles' bootstrap runs beside the IQM ones and its curves go into summary.json; the
    figure drawn from them is the one a summary without them (written before) computes afresh."""
    import shutil

    from jcpl_jax.measures import report

    summary = json.loads((grid / "pendulum" / "summary.json").read_text())
    profile = summary["performance_profile"]
    assert profile["taus"] == report.PROFILE_TAUS.tolist() and set(profile["labels"]) == set(summary["iqm_raw"])
    for curve in profile["labels"].values():
        fraction, low, high = (np.asarray(curve[k]) for k in ("fraction", "low", "high"))
        assert fraction.shape == (41,) and np.all((low <= fraction) & (fraction <= high))
        assert np.all(np.diff(fraction) <= 0)  # a profile falls with tau
    env = tmp_path / "pendulum"
    shutil.copytree(grid / "pendulum", env)
    del summary["performance_profile"]
    (env / "summary.json").write_text(json.dumps(summary))
    assert str(env / "figures" / "profiles.png") in report.make_figures(str(env), names=["profiles"])
    np.testing.assert_array_equal(matplotlib.image.imread(str(env / "figures" / "profiles.png")),
                                  matplotlib.image.imread(str(grid / "pendulum" / "figures" / "profiles.png")))


def test_score_run_scores_a_run_folder_against_a_grids_references(grid, monkeypatch, capsys):
    env = grid / "pendulum"
    out = _run_script("score_run.py", [str(env / "train"), "--references", str(env), "--reps", "200"],
                      monkeypatch, capsys)
    summary = json.load(open(env / "summary.json"))  # the grid's own measures, at TINY's 200 replicates
    rows = {"iqm": "normalised, paper CI", "iqm_seed": "normalised, seed-level CI",
            "iqm_raw": "raw return, paper CI", "iqm_raw_seed": "raw return, seed-level CI"}
    for method in ("hidden", "explicit", "predictive", "jcpl", "default"):
        assert out.count(f"| {method} | ") == 4 and f"  {method}: Q estimate" in out
        for key, name in rows.items():  # the same intervals as the grid's: whole agents at the seed level
            cells = [metrics.format_interval(summary[key][method].get(s)) for s in metrics.SUBSETS]
            assert f"| {method} | {name} | " + " | ".join(cells) + " |" in out, (key, method)
    import runpy
    import shutil
    import sys

    strict = grid.parent / "strict-references"  # a grid measured with another degenerate-context threshold
    shutil.copytree(env / "references", strict / "references")
    (strict / "summary.json").write_text(json.dumps({"normalisation": {"min_span_fraction": 0.5}}))
    out = _run_script("score_run.py", [str(env / "train"), "--references", str(strict), "--reps", "200"],
                      monkeypatch, capsys)
    from jcpl_jax.measures import references, report

    scores = np.load(env / "train" / "scores.npz")
    labels = scores["methods"].astype(str)
    returns = {l: scores["returns"][labels == l] for l in dict.fromkeys(labels)}
    rand = references.load(str(env), "pendulum", "random", scores["contexts"])
    default = references.load(str(env), "pendulum", "default", scores["contexts"], int(scores["train_steps"]))
    strict_iqm = report.iqm_measures(returns, rand, default, metrics.subset_masks(scores["interpolation"].astype(bool)),
                                     reps=200, min_span_fraction=0.5)["iqm"]["jcpl"]
    assert strict_iqm != {s: tuple(v) for s, v in summary["iqm"]["jcpl"].items()}  # the threshold matters here
    assert "| jcpl | normalised, paper CI | " + " | ".join(
        metrics.format_interval(strict_iqm.get(s)) for s in metrics.SUBSETS) + " |" in out

    monkeypatch.setattr(sys, "argv", ["score_run.py", str(grid / "missing"), "--references", str(env)])
    with pytest.raises(SystemExit, match="score_run.py: .*missing"):
        runpy.run_path(os.path.join(HERE, "..", "experiments", "score_run.py"), run_name="__main__")


@pytest.fixture(scope="module")
def nonfinite_grid(tmp_path_factory):
    """A grid whose runs 1, 2, 3, 6 train at NaN contexts (hidden seed 1, both explicit seeds, jcpl
    seed 0), under reproduce's default --nonfinite record: `grid`'s sweep (the same programs)."""
    out = tmp_path_factory.mktemp("nonfinite")
    import contextlib
    import io

    os.environ["JCPL_FAULT"] = "nonfinite-run:1,2,3,6"
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            code = _experiment("reproduce").main(["--envs", "pendulum", "--out", str(out)] + TINY)
    finally:
        del os.environ["JCPL_FAULT"]
    assert code == 0
    (out / "stderr.txt").write_text(err.getvalue())
    return out / "pendulum"


def test_a_grid_leaves_its_non_finite_runs_out_of_every_measure_by_name(nonfinite_grid):
    from jcpl_jax.measures import references, report

    env = nonfinite_grid
    assert (env / "train" / "status").read_text().startswith("finished")
    named = json.load(open(env / "train" / "summary.json"))["nonfinite"]
    assert sorted((r["method"], r["seed"]) for r in named) == [("explicit", 0), ("explicit", 1), ("hidden", 1),
                                                                ("jcpl", 0)]
    summary = json.load(open(env / "summary.json"))
    assert summary["nonfinite"] == {"hidden": [1], "jcpl": [0], "explicit": [0, 1], "predictive": [], "default": []}
    assert summary["seeds"] == {"hidden": 1, "predictive": 2, "jcpl": 1, "default": 2}
    assert "explicit" not in summary["iqm"] and "explicit" not in summary["auc"]
    assert len(summary["latent_mse"]["jcpl"]["per_seed"]) == 1 and np.isfinite(summary["latent_mse"]["jcpl"]["mean"])
    # every measure is the one of the finite runs alone: recomputed here from their rows
    scores = np.load(env / "train" / "scores.npz")
    labels, seeds = scores["methods"].astype(str), scores["seeds"]
    assert not np.isfinite(scores["returns"][(labels == "hidden") & (seeds == 1)]).all()
    kept = {"hidden": scores["returns"][(labels == "hidden") & (seeds == 0)],
            "predictive": scores["returns"][labels == "predictive"],
            "jcpl": scores["returns"][(labels == "jcpl") & (seeds == 1)], "default": scores["returns"][labels == "default"]}
    rand = references.load(str(env), "pendulum", "random", scores["contexts"])
    default = references.load(str(env), "pendulum", "default", scores["contexts"], int(scores["train_steps"]))
    np.testing.assert_allclose(default, kept["default"].mean((0, 2)), rtol=1e-6)
    interp = scores["interpolation"].astype(bool)
    again = report.iqm_measures(kept, rand, default, metrics.subset_masks(interp), reps=200)
    for key in ("iqm", "iqm_seed", "iqm_raw", "iqm_raw_seed"):
        for label in kept:
            for sub, interval in again[key][label].items():
                assert summary[key][label][sub] == pytest.approx(list(interval)), (key, label, sub)
    tables = (env / "tables.md").read_text()
    assert "| pendulum | explicit (non-finite: 2/2 seeds, left out) | n/a | n/a | n/a |" in tables
    assert "| pendulum | hidden (non-finite: 1/2 seeds, left out) | " in tables
    assert "n/a (non-finite)" in tables.split("**Table 2.**")[0]  # Table 1's explicit column
    assert (env / "figures" / "latents.png").is_file()
    err = (env.parent / "stderr.txt").read_text()
    assert "warning: non-finite values by env step" in err and "recorded: they train on" in err
    assert ("warning: pendulum: runs that went non-finite in training, left out of every measure: hidden seed(s) 1; "
            "explicit seed(s) 0, 1; jcpl seed(s) 0") in err


def test_score_run_leaves_the_non_finite_runs_out_as_the_grid_does(nonfinite_grid, monkeypatch, capsys):
    env = nonfinite_grid
    out = _run_script("score_run.py", [str(env / "train"), "--references", str(env), "--reps", "200"],
                      monkeypatch, capsys)
    summary = json.load(open(env / "summary.json"))
    assert "explicit: seeds 0, 1 went non-finite in training and are left out" in out
    assert "| explicit | " not in out and "  explicit: Q estimate" not in out
    for method in ("hidden", "jcpl", "default"):
        cells = [metrics.format_interval(summary["iqm_seed"][method].get(s)) for s in metrics.SUBSETS]
        assert f"| {method} | normalised, seed-level CI | " + " | ".join(cells) + " |" in out, method


def test_benchmark_on_a_cpu_says_it_skips_the_kernel_count_and_still_times_the_update(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert _experiment("benchmark").main(["--env", "pendulum", "--seeds", "1", "--updates", "4", "--methods", "hidden",
                                          "--chunk-steps", "10", "--chunks", "1", "--no-env-ceiling", "--profile",
                                          "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "--profile skipped: it counts GPU kernels per update, and this backend (cpu) launches none" in text
    assert "kernels per gradient update" not in text and "env instances" not in text  # no empty tables
    (row,) = [line for line in text.splitlines() if line.startswith("| hidden | 1 |")]
    ratio = float(row.split("|")[8])
    (trained,) = json.load(open(out))["training"]
    assert ratio > 0 and round(trained["ratio_to_update_ceiling"], 2) == ratio and "kernels_per_update" not in trained


def test_measure_workers_run_below_the_training_process():
    import concurrent.futures
    import multiprocessing

    from jcpl_jax.running import grid as grid_lib

    with concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                                initializer=grid_lib._worker_init) as pool:
        assert pool.submit(os.nice, 0).result() == min(19, os.nice(0) + 10)
        assert pool.submit(os.getenv, "JAX_PLATFORMS").result() == "cpu"


def test_the_rejax_peer_is_skipped_by_name_when_absent_and_timed_from_its_set_up(monkeypatch, tmp_path, capsys):
    """benchmark.py --peer rejax: without rejax one line says so and the JSON holds no peers; with it,
    rejax's wall time counts its `SAC.create` as ours counts `make_trainer` (a stub rejax whose set-up
    takes 0.3 s: the wall exceeds compile + run by that)."""
    import types

    import jax.numpy as jnp

    benchmark = _experiment("benchmark")
    monkeypatch.setitem(sys.modules, "rejax", None)  # `import rejax` raises ImportError
    out = tmp_path / "peer.json"
    assert benchmark.main(["--peer", "rejax", "--skip-sac", "--out", str(out)]) == 0
    assert "--peer rejax skipped: rejax is not importable here" in capsys.readouterr().out
    assert json.load(open(out))["peers"] == []

    class Algo:
        def replace(self, **_):
            return self

        def train(self, key):
            return jnp.sum(key.astype(jnp.float32))

    def create(**_):
        time.sleep(0.3)
        return Algo()

    monkeypatch.setitem(sys.modules, "rejax", types.SimpleNamespace(SAC=types.SimpleNamespace(create=create)))
    r = benchmark.peer_rejax(2, 100, 10)
    assert r["who"] == "rejax SAC" and r["seeds"] == 2
    assert r["wall_s"] >= r["compile_s"] + r["run_s"] + 0.3


def test_each_peer_measurement_runs_in_a_fresh_process_and_a_failed_one_is_named(monkeypatch, tmp_path):
    """`_peer_fresh` times one side in a child process (a stub rejax on its path, whose `SAC.create`
    records the child's pid): the result comes back from the child, and a child that fails raises
    an error naming the side and S."""
    benchmark = _experiment("benchmark")
    (tmp_path / "rejax").mkdir()
    (tmp_path / "rejax" / "__init__.py").write_text(
        "import os, types, jax.numpy as jnp\n"
        f"PIDS = {str(tmp_path / 'pids')!r}\n"
        "class Algo:\n"
        "    def replace(self, **_): return self\n"
        "    def train(self, key): return jnp.sum(key.astype(jnp.float32))\n"
        "def create(**kw):\n"
        "    if kw['total_timesteps'] == 13: raise SystemExit(3)\n"
        "    open(PIDS, 'a').write(f'{os.getpid()}\\n'); return Algo()\n"
        "SAC = types.SimpleNamespace(create=create)\n")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    r = benchmark._peer_fresh("rejax", 3, 100, 10)
    assert r["who"] == "rejax SAC" and r["seeds"] == 3 and r["env_steps_per_s"] > 0
    assert r["wall_s"] >= r["compile_s"] + r["run_s"]
    pids = (tmp_path / "pids").read_text().split()
    assert len(pids) == 1 and int(pids[0]) != os.getpid()
    with pytest.raises(RuntimeError, match="the rejax measurement at S = 2 failed"):
        benchmark._peer_fresh("rejax", 2, 13, 10)


def test_each_claim_is_decided_by_the_ci_of_its_difference(grid):
    from jcpl_jax.measures import claims

    rows = claims.all_claims(str(grid), reps=200)
    names = [r["claim"] for r in rows]
    for subset in metrics.SUBSETS:
        assert f"pendulum: jcpl > predictive (Table 2, {subset})" in names
    assert "pendulum: jcpl > hidden (Table 1, AUC)" in names and any("matches explicit" in n for n in names)
    for r in rows:
        point, low, high = r["difference"]
        assert low <= point <= high and r["verdict"] == metrics.verdict(r["difference"], r["margin"])
        assert (r["margin"] is not None) == ("matches" in r["claim"])
    assert claims.table(rows).count("\n") == len(rows) + 1
    # another results root's verdicts as a column, matched by claim ("-" where it lacks the claim)
    lines = claims.table(rows, [rows, rows[:1]]).splitlines()
    assert lines[0].endswith("| verdict | replicates |") and lines[1].count("---") == 6
    for r, line in zip(rows, lines[2:]):
        own = r["verdict"][0].upper()
        assert line.endswith(f"| {own} / {own if r is rows[0] else '-'} |"), line


def test_seed_groups_pool_into_one_grids_measures(grid, tmp_path):
    from jcpl_jax.running import groups

    second = tmp_path / "second"
    assert _experiment("reproduce").main(["--envs", "pendulum", "--out", str(second), "--first-seed", "2"] + TINY) == 0
    scores = np.load(second / "pendulum" / "train" / "scores.npz")
    assert sorted(set(scores["seeds"].tolist())) == [2, 3]  # the group's own seeds
    pooled = tmp_path / "pooled"
    (summary,) = groups.merge([str(grid), str(second)], str(pooled), reps=200)
    assert summary["seeds"] == {m: 4 for m in ("hidden", "explicit", "predictive", "jcpl", "default")}
    merged = np.load(pooled / "pendulum" / "train" / "scores.npz")
    first = np.load(grid / "pendulum" / "train" / "scores.npz")
    np.testing.assert_array_equal(merged["returns"][:10], first["returns"])
    assert merged["returns_own"].shape == (20, 10, 3) and (pooled / "summary.md").is_file()
    assert np.load(pooled / "pendulum" / "references" / "random.npz")["returns"].shape[0] == 4
    (again,) = groups.merge([str(grid)], str(pooled), reps=200)  # pooled again into the same folder
    assert again["seeds"] == {m: 2 for m in summary["seeds"]}
    with pytest.raises(ValueError, match="more than once"):
        groups.merge([str(grid), str(grid)], str(tmp_path / "twice"), reps=200)
