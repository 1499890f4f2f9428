"""Every CLI on bad input: non-zero exit, one clear line on stderr, no traceback, nothing touched."""

import importlib.util
import os
import shutil

import pytest

from jcpl_jax import evaluate, train

HERE = os.path.dirname(__file__)
TINY = ["--steps", "600", "--learning-starts", "200", "--hidden-sizes", "16", "16", "--batch-size", "16",
        "--log-every", "100", "--eval-episodes", "1"]


def _reproduce_main(argv):
    spec = importlib.util.spec_from_file_location("reproduce", os.path.join(HERE, "..", "experiments", "reproduce.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main(argv)


MAINS = {"train": train.main, "evaluate": evaluate.main, "reproduce": _reproduce_main}


def _snapshot(folder):
    """Every results file's modification time (the writers' lock, `.lock`, is no result: each
    command that checks a folder takes it)."""
    return {os.path.join(d, f): os.stat(os.path.join(d, f)).st_mtime_ns
            for d, _, files in os.walk(folder) for f in files if f != ".lock"}


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("done") / "run"
    assert train.main(TINY + ["--out", str(out)]) == 0
    return out


def _copy(run, tmp_path, name):
    dst = tmp_path / name
    shutil.copytree(run, dst)
    return dst


def _expect_failure(capsys, which, argv, fragment, untouched=None):
    before = _snapshot(untouched) if untouched else None
    try:
        code = MAINS[which](argv)
    except SystemExit as e:
        code = e.code
    err = capsys.readouterr().err
    lines = [l for l in err.splitlines() if l.strip()]
    assert code not in (0, None), f"{which} {argv} exited 0"
    assert "Traceback" not in err, err
    assert len(lines) == 1, err
    assert fragment in lines[0], lines[0]
    if untouched:
        assert _snapshot(untouched) == before, "existing results were modified"
    return lines[0]


TRAIN_CASES = [
    (["--env", "humanoid"], "unknown environment 'humanoid'"),
    (["--method", "oracle"], "unknown method 'oracle'"),
    (["--steps", "0"], "--steps must be positive, got 0"),
    (["--steps", "-5"], "--steps must be positive, got -5"),
    (["--steps", "1000000000000000"], "too large"),
    (["--steps", "abc"], "not an integer: 'abc'"),
    (["--steps", "4000"], "must exceed the warm-up"),
    (["--seeds", "0"], "--seeds must be positive, got 0"),
    (["--seeds", "10000000"], "more than this process's devices'"),
    (["--batch-size", "0"], "--batch-size must be positive"),
    (["--batch-size", "1000000000"], "more than this process's devices'"),
    (["--hidden-sizes", "0"], "must be a positive integer"),
    (["--tau", "fast"], "not a number: 'fast'"),
    (["--num-envs", "7"], "multiple of |C_train| = 5"),
    (["--encoder-grad", "value"], "invalid choice: 'value'"),
    (["--eval-episodes", "-1"], "--eval-episodes must be >= 0"),
    (["--checkpoint-every", "-1"], "--checkpoint-every must be >= 0"),
    (["--out", "/proc/jcpl-run"], "cannot write the run folder /proc/jcpl-run"),
    (["--resume", "/nonexistent/run"], "not a run folder"),
]


@pytest.mark.parametrize("argv, fragment", TRAIN_CASES, ids=[" ".join(a)[:40] for a, _ in TRAIN_CASES])
def test_train_rejects(capsys, tmp_path, argv, fragment):
    out = tmp_path / "new"
    extra = [] if "--out" in argv or "--resume" in argv else ["--out", str(out)]
    _expect_failure(capsys, "train", argv + extra, fragment)
    assert not out.exists()


@pytest.mark.parametrize("which", ["train", "evaluate", "reproduce"])
def test_every_cli_rejects_a_bad_threefry_setting(capsys, monkeypatch, tmp_path, finished_run, which):
    monkeypatch.setenv("JCPL_THREEFRY_KERNEL", "all")
    argv = {"train": TINY + ["--out", str(tmp_path / "new")], "evaluate": [str(finished_run)],
            "reproduce": ["--envs", "pendulum", "--out", str(tmp_path / "new")]}[which]
    _expect_failure(capsys, which, argv, "JCPL_THREEFRY_KERNEL must be 'one-shot' (the default) or 'off', got 'all'",
                    untouched=finished_run)
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("var, value, message", [
    ("JCPL_COMPILE_NICE", "-5", "JCPL_COMPILE_NICE must be a nice value from 0 to 19, got '-5'"),
    ("JCPL_PEER_TIMEOUT_S", "0", "JCPL_PEER_TIMEOUT_S must be a whole number of seconds >= 1, got '0'"),
    ("JCPL_CPU_OPT_LEVEL", "4", "JCPL_CPU_OPT_LEVEL must be an XLA optimisation level from 0 to 3, got '4'"),
])
def test_a_bad_launch_variable_is_named_before_anything_runs(capsys, monkeypatch, tmp_path, var, value, message):
    monkeypatch.setenv(var, value)
    _expect_failure(capsys, "train", TINY + ["--out", str(tmp_path / "new")], message)
    assert not (tmp_path / "new").exists()


def test_train_resume_of_a_corrupt_config(capsys, finished_run, tmp_path):
    run = _copy(finished_run, tmp_path, "corrupt-config")
    (run / "config.json").write_text("{not json")
    _expect_failure(capsys, "train", ["--resume", str(run)], "config.json is damaged", untouched=run)
    (run / "manifest.json").unlink()  # a folder without checksums (an older version's): the parse says it
    _expect_failure(capsys, "train", ["--resume", str(run)], "config.json is corrupt", untouched=run)


def test_train_resume_of_a_corrupt_checkpoint(capsys, finished_run, tmp_path):
    run = _copy(finished_run, tmp_path, "corrupt-checkpoint")
    (run / "status").write_text("failed: killed\n")
    for f in (run / "checkpoint").rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    _expect_failure(capsys, "train", ["--resume", str(run)], "can be restored", untouched=run)


def test_train_resume_with_another_config(capsys, finished_run):
    _expect_failure(capsys, "train", ["--resume", str(finished_run), "--batch-size", "64"],
                    "batch_size (saved 16, given 64)", untouched=finished_run)


EVAL_CASES = [
    (["/nonexistent/run"], "not a run folder"),
    ([], "give a RUN_DIR"),
    (["--random"], "--random needs --env"),
    (["--random", "--env", "humanoid"], "--random needs --env"),
    (["--random", "--env", "pendulum", "--seeds", "0"], "--seeds must be positive"),
    (["--random", "--env", "pendulum", "--out", "/proc/jcpl-ref"], "cannot write /proc/jcpl-ref"),
    (["--episodes", "0", "x"], "--episodes must be positive"),
    (["--episodes", "many", "x"], "invalid int value: 'many'"),
]


@pytest.mark.parametrize("argv, fragment", EVAL_CASES, ids=[" ".join(a)[:40] for a, _ in EVAL_CASES])
def test_evaluate_rejects(capsys, argv, fragment):
    _expect_failure(capsys, "evaluate", argv, fragment)


def test_evaluate_corrupt_run_folders(capsys, finished_run, tmp_path):
    run = _copy(finished_run, tmp_path, "bad-config")
    (run / "config.json").write_text("[]")
    _expect_failure(capsys, "evaluate", [str(run)], "config.json is damaged", untouched=run)
    (run / "manifest.json").unlink()
    _expect_failure(capsys, "evaluate", [str(run)], "config.json is corrupt", untouched=run)
    run = _copy(finished_run, tmp_path, "bad-checkpoint")
    for f in (run / "checkpoint").rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    _expect_failure(capsys, "evaluate", [str(run)], "an older one is not evaluated in its place", untouched=run)
    run = _copy(finished_run, tmp_path, "unfinished")
    (run / "status").write_text("running\n")
    _expect_failure(capsys, "evaluate", [str(run)], "has not finished training", untouched=run)


REPRO_CASES = [
    (["--envs", "humanoid"], "unknown environment 'humanoid'"),
    (["--methods", "oracle", "default"], "unknown method 'oracle'"),
    (["--methods", "hidden", "jcpl"], "must include default"),
    (["--seeds", "0"], "--seeds must be positive"),
    (["--seeds", "ten"], "invalid int value: 'ten'"),
    (["--steps", "100"], "must exceed the warm-up"),
    (["--ablations", "bigger-networks"], "invalid choice: 'bigger-networks'"),
    (["--out", "/proc/jcpl-results"], "cannot write --out /proc/jcpl-results"),
]


@pytest.mark.parametrize("argv, fragment", REPRO_CASES, ids=[" ".join(a)[:40] for a, _ in REPRO_CASES])
def test_reproduce_rejects(capsys, tmp_path, argv, fragment):
    out = tmp_path / "results"
    extra = [] if "--out" in argv else ["--out", str(out)]
    _expect_failure(capsys, "reproduce", argv + extra, fragment)
    assert not out.exists()


def test_train_resume_of_a_checkpoint_from_an_older_version(capsys, finished_run, tmp_path):
    """A checkpoint whose state has another structure (here: the replay's field-per-array layout
    before the packed rows) fails with one short line that says so, and is left on disk."""
    from jcpl_jax.running import restore
    from jcpl_jax.running.checkpoint import Checkpointer

    run = _copy(finished_run, tmp_path, "older-version")
    (run / "status").write_text("failed: killed\n")
    trainer, sweep, _ = restore.load_run(str(run))
    resumed = restore.restore_checkpoint(trainer, sweep, Checkpointer(str(run / "checkpoint")))
    buffer = resumed.state.buffer
    older = resumed.state.replace(buffer={"data": buffer.data, "count": buffer.count, "position": buffer.position})
    shutil.rmtree(run / "checkpoint")
    ckpt = Checkpointer(str(run / "checkpoint"))
    ckpt.save(resumed.learn_iters_done, older, resumed.records,
              {"learn_iters_done": resumed.learn_iters_done, "labels": sweep.labels, "seeds": sweep.seeds,
               "padding": sweep.padding})
    ckpt.close()
    import json

    import jcpl_jax

    saved = json.loads((run / "config.json").read_text())
    (run / "manifest.json").unlink()  # an older version wrote no checksums
    (run / "config.json").write_text(json.dumps({**saved, "jcpl_jax": "0.1.0"}))  # as an older version wrote it
    line = _expect_failure(capsys, "train", ["--resume", str(run)], "written by jcpl_jax 0.1.0", untouched=run)
    assert f"this is jcpl_jax {jcpl_jax.__version__}" in line and len(line) < 600
    (run / "config.json").write_text(json.dumps(saved))  # this version's folder: the state's structure is named
    line = _expect_failure(capsys, "train", ["--resume", str(run)], "structured differently from this config's",
                           untouched=run)
