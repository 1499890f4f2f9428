"""Fault injection: a run killed at any moment resumes to the numbers of an uninterrupted run.

Each case starts `python -m jcpl_jax.train` in a subprocess with `JCPL_FAULT=<point>:<signal>`
(`jcpl_jax.faults`): the process signals itself on reaching that point. SIGTERM must end it with
status 143, `status` saying `failed: interrupted by SIGTERM at <phase>; resume with: ...` and no
half-written file; SIGKILL leaves a `running` status that readers see as stale. Either way
`--resume` must finish the run, its curves and scores bitwise those of the uninterrupted run.
"""

import errno
import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from jcpl_jax.running import run_folder

# each case runs TINY in two processes (and shares its programs with test_reliability's TINY):
# they compile at XLA's level 1 (tests/conftest.py)
pytestmark = pytest.mark.optimised

ROOT = os.path.join(os.path.dirname(__file__), "..")
TINY = ["--env", "pendulum", "--method", "jcpl", "--seeds", "2", "--steps", "1200", "--learning-starts", "400",
        "--hidden-sizes", "32", "32", "--batch-size", "32", "--log-every", "100", "--checkpoint-every", "300",
        "--eval-episodes", "2", "--no-tensorboard"]
PHASES = {"compile": "compilation", "warmup": "warm-up", "checkpoint-write": "warm-up",  # the warm-up's checkpoint
          "checkpoint-write#2": "learning", "chunk": "learning", "evaluation": "evaluation",
          "file-write:scores.npz": "writing files", "file-write:summary.json": "writing files"}


def _train(args, fault=None, timeout=300):
    env = {**os.environ}
    env.pop("JCPL_FAULT", None)
    if fault:
        env["JCPL_FAULT"] = fault
    return subprocess.run([sys.executable, "-m", "jcpl_jax.train", *args], env=env, capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def _outputs(run):
    curves, scores = np.load(run / "curves.npz"), np.load(run / "scores.npz")
    return {**{f"curves.{k}": curves[k] for k in curves.files}, **{f"scores.{k}": scores[k] for k in scores.files}}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("faults") / "uninterrupted"
    proc = _train(TINY + ["--out", str(out)])
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (out / "status").is_file() and not (out / "tensorboard").exists()  # --no-tensorboard writes none
    return out


def _leftovers(run):
    """Temporary files of atomic writes and orbax folders of unfinished checkpoints."""
    found = [p.name for p in run.iterdir() if p.name.startswith(".tmp-")]
    ckpt = run / "checkpoint"
    return found + ([p.name for p in ckpt.iterdir() if "tmp" in p.name] if ckpt.exists() else [])


def _interrupt_and_resume(reference, tmp_path, point, sig):
    run = tmp_path / "run"
    proc = _train(TINY + ["--out", str(run)], fault=f"{point}:{sig}")
    status = run_folder.read_status(str(run))
    if sig.startswith("SIGTERM"):
        assert proc.returncode == 128 + signal.SIGTERM, proc.stderr[-2000:]
        assert status["state"] == "failed", status
        assert status["reason"].startswith(f"interrupted by SIGTERM at {PHASES[point]}"), status
        assert f"resume with: python -m jcpl_jax.train --resume {run}" in status["reason"]
        assert not [f for f in _leftovers(run) if f.startswith(".tmp-")]  # every file written whole
    else:
        assert proc.returncode == -signal.SIGKILL
        assert status["state"] == "running" and run_folder.is_stale(str(run))
        assert run_folder.describe_status(str(run)).startswith("stale (last heartbeat")
    ckpt = run / "checkpoint"
    saved = ckpt.exists() and any(p.name.isdigit() for p in ckpt.iterdir())  # a complete checkpoint
    resumed = _train(["--resume", str(run)])
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    afresh = "holds no complete checkpoint yet: starting it afresh" in resumed.stderr
    assert afresh == (not saved), resumed.stderr[-2000:]
    assert run_folder.get_status(str(run)) == "finished"
    assert _leftovers(run) == []
    ours, theirs = _outputs(run), _outputs(reference)
    assert ours.keys() == theirs.keys()
    for k in theirs:
        np.testing.assert_array_equal(ours[k], theirs[k], err_msg=k)
    return proc, resumed


SLOW = ["compile", "warmup", "evaluation"]
# SIGTERM at the chunk is delivered twice: `timeout` sends its signal to the child and then to the
# child's process group, so the driver gets one request twice (a 10x-budget Ant grid on an H200
# once stopped at once from it and its resume lost 17 000 steps). The repeat must not count as the
# second signal that stops at once; a single delivery is the other points' SIGTERM.
FAST = [("chunk", "SIGTERMx2"), ("chunk", "SIGKILL"), ("checkpoint-write#2", "SIGTERM"),
        ("checkpoint-write#2", "SIGKILL"), ("file-write:scores.npz", "SIGTERM"), ("file-write:scores.npz", "SIGKILL")]


@pytest.mark.parametrize("point, sig", FAST)
def test_fault_then_resume(reference, tmp_path, point, sig):
    proc, _ = _interrupt_and_resume(reference, tmp_path, point, sig)
    if sig == "SIGTERMx2":
        assert "interrupted by SIGTERM at learning, env step" in proc.stderr, proc.stderr[-2000:]  # the driver's stop


# SIGKILL is not handled, so what it tests is the state on disk at the kill: FAST's kills mid-chunk,
# mid-checkpoint (an orbax temporary folder) and mid-file (an atomic write's temporary half), and
# here the kill before anything is saved; a kill in the warm-up leaves what a kill in compilation
# leaves, one in the evaluation a subset of what a kill while scores.npz is written leaves. SIGTERM
# at each phase the handler names: FAST's learning and writing files, here compilation, warm-up and
# evaluation. (The warm-up's own checkpoint write and summary.json's write run the code of FAST's
# checkpoint-write#2 and scores.npz cases.)
SLOW_CASES = [(p, "SIGTERM") for p in SLOW] + [("compile", "SIGKILL")]


@pytest.mark.slow
@pytest.mark.parametrize("point, sig", SLOW_CASES)
def test_fault_then_resume_in_the_other_phases(reference, tmp_path, point, sig):
    _, resumed = _interrupt_and_resume(reference, tmp_path, point, sig)
    # a signal during compilation comes before anything is saved, so the resume starts afresh; one
    # during the warm-up may find the warm-up's checkpoint written before the process stops (the
    # watchdog lets a write in progress finish), and `_interrupt_and_resume` checks either way
    if point == "compile":
        assert "holds no complete checkpoint yet: starting it afresh" in resumed.stderr


@pytest.mark.parametrize("errno_name", ["ENOSPC", "EROFS"])
def test_a_failing_checkpoint_write_keeps_the_last_good_one(reference, tmp_path, errno_name):
    """A full disk or a read-only folder while a checkpoint is written (the first one after the
    warm-up's): one line, status failed, the warm-up's checkpoint kept, and a resume that finishes
    (after ENOSPC: the two leave the same folder behind, and the resume is the rest of the test's time)."""
    run = tmp_path / "run"
    first = _train(TINY + ["--out", str(run)], fault=f"checkpoint-write#2:{errno_name}")
    assert first.returncode == 1, first.stderr[-2000:]
    lines = [l for l in first.stderr.splitlines() if "error" in l]
    assert len(lines) == 1 and f"writing results to {run} failed" in lines[0] and "Traceback" not in first.stderr
    status = run_folder.read_status(str(run))
    assert status["state"] == "failed" and os.strerror(getattr(errno, errno_name)) in status["reason"]
    assert "0" in [p.name for p in (run / "checkpoint").iterdir()]  # the warm-up's checkpoint is kept
    if errno_name != "ENOSPC":
        return
    resumed = _train(["--resume", str(run)])
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    ours, theirs = _outputs(run), _outputs(reference)
    for k in theirs:
        np.testing.assert_array_equal(ours[k], theirs[k], err_msg=k)


@pytest.mark.slow
def test_reproduce_resumes_a_stale_grid_and_evaluate_names_it(tmp_path):
    """A grid killed with SIGKILL mid-training leaves its sweep `running`: readers call it stale, and
    the same reproduce command resumes it to the numbers of an uninterrupted grid."""
    args = ["--envs", "pendulum", "--methods", "default", "--seeds", "1", "--steps", "1200",
            "--learning-starts", "400", "--episodes", "2", "--hidden-sizes", "32", "32", "--batch-size", "32",
            "--log-every", "100", "--checkpoint-every", "300", "--bootstrap-reps", "50", "--workers", "0",
            "--no-interventions"]
    reproduce = lambda out, fault=None: subprocess.run(
        [sys.executable, "-m", "jcpl_jax.reproduce", *args, "--out", str(out)], capture_output=True, text=True,
        timeout=600, cwd=ROOT, env={**{k: v for k, v in os.environ.items() if k != "JCPL_FAULT"},
                                    **({"JCPL_FAULT": fault} if fault else {})})
    whole = reproduce(tmp_path / "whole")
    assert whole.returncode == 0, whole.stderr[-2000:]
    killed = reproduce(tmp_path / "killed", fault="chunk#3:SIGKILL")
    assert killed.returncode == -signal.SIGKILL
    train = tmp_path / "killed" / "pendulum" / "train"
    assert run_folder.is_stale(str(train))
    evaluate = subprocess.run([sys.executable, "-m", "jcpl_jax.evaluate", str(train)], capture_output=True,
                              text=True, timeout=300, cwd=ROOT)
    assert evaluate.returncode == 2 and "status: stale (last heartbeat" in evaluate.stderr
    again = reproduce(tmp_path / "killed")
    assert again.returncode == 0, again.stderr[-2000:]
    assert "stale (last heartbeat" in again.stderr and "resuming it" in again.stderr
    ours, theirs = _outputs(train), _outputs(tmp_path / "whole" / "pendulum" / "train")
    for k in theirs:
        np.testing.assert_array_equal(ours[k], theirs[k], err_msg=k)
