"""No command damages a run folder it was not asked to continue: the same train command twice, other
flags into a finished run, --overwrite, two writers at once, a dead holder's lock, another host's."""

import json
import os
import shutil
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from jcpl_jax import api, evaluate, reproduce, train
from jcpl_jax.running import folder_lock, run_folder

ARGS = ["--env", "pendulum", "--steps", "600", "--learning-starts", "200", "--batch-size", "16", "--hidden-sizes",
        "16", "16", "--log-every", "100", "--seeds", "1", "--eval-episodes", "1", "--no-tensorboard"]
LONG_AGO = time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(0))  # a heartbeat far older than any stale limit
FILES = ("status", "config.json", "summary.json", "curves.npz", "scores.npz", "latents.npz")


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("finished") / "run"
    assert train.main(ARGS + ["--out", str(out)]) == 0
    return out


def _copy(src, tmp_path, name="run"):
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


def _bytes(folder) -> dict:
    return {f: (folder / f).read_bytes() for f in FILES}


def _one_line_error(capsys) -> str:
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "Traceback" not in err[0], err
    return err[0]


@pytest.mark.parametrize("extra", [[], ["--steps", "800"]], ids=["same flags", "other flags"])
def test_train_into_a_finished_run_refuses_and_changes_nothing(finished, tmp_path, capsys, extra):
    run = _copy(finished, tmp_path)
    before = _bytes(run)
    capsys.readouterr()
    assert train.main(ARGS + ["--out", str(run)] + extra) == 2
    line = _one_line_error(capsys)
    assert f"{run} holds a run (finished)" in line and f"--resume {run}" in line and "--overwrite" in line
    assert _bytes(run) == before  # status, config, scores: byte for byte
    assert sorted(os.listdir(run)) == sorted(os.listdir(finished))


def test_the_api_refuses_a_folder_that_holds_a_run(finished, tmp_path):
    run = _copy(finished, tmp_path)
    config, _, _ = __import__("jcpl_jax.running.restore", fromlist=["read_run"]).read_run(str(run))
    with pytest.raises(api.RunFolderExists, match="holds a run"):
        api.train_sweep(config, out=str(run))


def test_overwrite_moves_the_old_run_aside_whole_and_says_so(finished, tmp_path, capsys):
    run = _copy(finished, tmp_path)
    before = _bytes(run)
    capsys.readouterr()
    assert train.main(ARGS + ["--out", str(run), "--overwrite", "--seed", "3"]) == 0
    err = capsys.readouterr().err
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("run.replaced-")]
    assert len(aside) == 1 and f"moved the run that was in {run} aside to {aside[0]}" in err
    assert _bytes(aside[0]) == before  # the old run, whole
    assert run_folder.get_status(str(run)) == "finished"
    assert json.loads((run / "config.json").read_text())["seeds"] == [3]
    with pytest.raises(SystemExit) as exit_info:  # a usage error: argparse's exit
        train.main(ARGS + ["--out", str(run), "--resume", str(run), "--overwrite"])
    assert exit_info.value.code == 2 and "give one of them" in capsys.readouterr().err


def _holder(folder, tmp_path):
    """A process of its own holding `folder`'s lock until killed."""
    ready = tmp_path / f"ready-{folder.name}"
    code = ("import sys, time\nfrom jcpl_jax.running import folder_lock\n"
            f"with folder_lock.held({str(folder)!r}, 'the test holder'):\n"
            f"    open({str(ready)!r}, 'w').close()\n    time.sleep(120)\n")
    proc = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.time() + 60
    while not ready.exists():
        assert proc.poll() is None and time.time() < deadline, "the holder did not take the lock"
        time.sleep(0.1)
    return proc


def test_a_second_writer_is_refused_naming_the_holder(finished, tmp_path, capsys):
    run = _copy(finished, tmp_path)
    (run / "status").write_text("failed: interrupted by SIGTERM at learning\n")  # resumable, were it free
    before = _bytes(run)
    proc = _holder(run, tmp_path)
    try:
        capsys.readouterr()
        for command, argv in ((train, ["--resume", str(run)]), (train, ARGS + ["--out", str(run), "--overwrite"]),
                              (evaluate, [str(run)])):
            assert command.main(argv) == 2
            line = _one_line_error(capsys)
            assert f"is being written by pid {proc.pid} on {socket.gethostname()} (the test holder" in line, line
        proc.kill()
        proc.wait()
        root = tmp_path / "grid"
        root.mkdir()
        proc = _holder(root, tmp_path)  # a grid into a results root another process writes
        assert reproduce.main(["--envs", "pendulum", "--out", str(root), "--steps", "600", "--learning-starts", "200",
                               "--seeds", "1"]) == 2
        assert f"is being written by pid {proc.pid}" in _one_line_error(capsys)
    finally:
        proc.kill()
        proc.wait()
    assert _bytes(run) == before


def test_reproduce_force_moves_an_env_folder_aside_whole_before_redoing_it(finished, tmp_path, capsys):
    """`reproduce --force` redoes an env from an empty folder; the old one is kept whole beside it."""
    from jcpl_jax.running import grid, restore

    root = tmp_path / "results"
    env_dir = root / "pendulum"
    _copy(finished, env_dir, "train")
    (env_dir / "summary.json").write_text("{}")
    before = {f: (env_dir / "train" / f).read_bytes() for f in FILES}
    config, labels, seeds = restore.read_run(str(env_dir / "train"))
    settings = grid.GridSettings(out=str(root), labels=tuple(dict.fromkeys(labels)), seeds=len(set(seeds)),
                                 episodes=1, force=True)
    capsys.readouterr()
    job = grid.plan("pendulum", config, settings)
    (aside,) = [p for p in root.iterdir() if p.name.startswith("pendulum.replaced-")]
    assert f"moved the old {env_dir} aside to {aside}" in capsys.readouterr().err
    assert {f: (aside / "train" / f).read_bytes() for f in FILES} == before and (aside / "summary.json").is_file()
    assert not env_dir.exists() and job.trainer is not None and not job.resume


def test_a_dead_holders_lock_is_taken_over_and_the_takeover_said(tmp_path, capsys):
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = {"pid": int(gone.stdout), "host": socket.gethostname(), "command": "python -m jcpl_jax.train ...",
            "since": LONG_AGO}
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / folder_lock.LOCK).write_text(json.dumps(dead))
    with folder_lock.held(str(folder), "the new holder"):
        assert json.loads((folder / folder_lock.LOCK).read_text())["pid"] == os.getpid()
    assert f"took over the lock of {folder} from pid {dead['pid']}" in capsys.readouterr().err
    assert (folder / folder_lock.LOCK).read_text() == ""  # released cleanly: nothing to take over next time
    with folder_lock.held(str(folder)):
        pass
    assert "took over" not in capsys.readouterr().err


def test_another_hosts_lock_holds_while_its_heartbeat_is_fresh(tmp_path, capsys):
    folder = tmp_path / "run"
    folder.mkdir()
    remote = {"pid": 4242, "host": "elsewhere", "command": "python -m jcpl_jax.train ...", "since": "now"}
    (folder / folder_lock.LOCK).write_text(json.dumps(remote))
    run_folder.set_status(str(folder), "running", heartbeat={"host": "elsewhere", "pid": 4242,
                                                              "heartbeat": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    with pytest.raises(folder_lock.FolderBusy, match="pid 4242 on elsewhere"):
        with folder_lock.held(str(folder)):
            pass
    run_folder.set_status(str(folder), "running", heartbeat={"host": "elsewhere", "pid": 4242,
                                                              "heartbeat": LONG_AGO})
    with folder_lock.held(str(folder)):  # its heartbeat is stale: taken over
        pass
    assert "took over the lock" in capsys.readouterr().err


def _flip(path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def test_a_finished_run_carries_a_manifest_of_its_results_files(finished):
    manifest = json.loads((finished / "manifest.json").read_text())
    assert set(manifest["files"]) == {"config.json", "summary.json", "curves.npz", "scores.npz", "latents.npz"}


@pytest.mark.parametrize("name", ["config.json", "summary.json", "curves.npz", "scores.npz", "latents.npz"])
@pytest.mark.parametrize("damage", ["flipped", "truncated"])
def test_every_reader_names_a_damaged_results_file_and_changes_nothing(finished, tmp_path, capsys, name, damage):
    """Each reader verifies the files it reads: the report (and the notebooks' and experiments'
    loaders, through `report.load_env`) every results file; evaluate, resume and load_policy the
    config (the scores they would rewrite)."""
    from jcpl_jax.measures import report

    run = _copy(finished, tmp_path / "env", "train")  # as a grid's env folder holds its sweep
    path = run / name
    _flip(path) if damage == "flipped" else path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 3])
    before = {f: (run / f).read_bytes() for f in FILES}
    with pytest.raises(ValueError, match=f"{path} is damaged"):
        report.load_env(str(tmp_path / "env"))
    if name == "config.json":
        capsys.readouterr()
        with pytest.raises(SystemExit) as exit_info:
            evaluate.main([str(run)])
        assert exit_info.value.code == 2 and f"{path} is damaged" in _one_line_error(capsys)
        with pytest.raises(ValueError, match=f"{path} is damaged"):
            api.load_policy(str(run))
        with pytest.raises(SystemExit) as exit_info:
            train.main(["--resume", str(run)])
        assert exit_info.value.code == 2 and f"{path} is damaged" in _one_line_error(capsys)
    assert {f: (run / f).read_bytes() for f in FILES} == before and sorted(os.listdir(run)) == sorted(os.listdir(finished))


def _strict_json(path):
    """Parses `path` as RFC 8259 JSON (no NaN, Infinity), as strict parsers elsewhere would."""
    def refuse(name):
        raise ValueError(f"{path}: {name} is not JSON")
    return json.loads(path.read_text(), parse_constant=refuse)


def test_results_files_are_strict_json_honour_the_umask_and_record_resolved_values(finished):
    from jcpl_jax.config import RunConfig

    config = _strict_json(finished / "config.json")
    _strict_json(finished / "summary.json")
    assert config["config"]["sac"]["target_entropy"] is None  # NaN ("-|A|") written as null ...
    assert np.isnan(RunConfig.from_dict(config["config"]).sac.target_entropy)  # ... and read back as NaN
    assert config["config"]["num_envs"] == 0  # as given; the values it stood for:
    assert config["resolved"]["num_envs"] == 5 and config["resolved"]["target_entropy"] == -1.0
    assert config["resolved"]["train_contexts"] == pytest.approx([0.07, 0.16, 0.34, 0.73, 1.58], abs=0.006)
    mask = os.umask(0)
    os.umask(mask)
    for name in FILES + ("manifest.json",):
        assert os.stat(finished / name).st_mode & 0o777 == 0o666 & ~mask, name


def test_an_atomic_write_gets_the_mode_the_umask_gives(tmp_path):
    from jcpl_jax import files

    old = os.umask(0o027)
    try:
        files.write_json(str(tmp_path / "a.json"), {"x": float("nan"), "y": [1.0, float("inf")]})
    finally:
        os.umask(old)
    assert os.stat(tmp_path / "a.json").st_mode & 0o777 == 0o640
    assert _strict_json(tmp_path / "a.json") == {"x": None, "y": [1.0, None]}


def _largest_state_array_file(checkpoint):
    """The file holding most of a checkpoint's state array bytes (orbax's OCDBT data files)."""
    return max((checkpoint / "state" / "ocdbt.process_0" / "d").iterdir(), key=lambda f: f.stat().st_size)


@pytest.mark.parametrize("damage", ["every file", "one array byte"])
def test_a_damaged_checkpoint_is_refused_by_readers_and_nothing_older_is_evaluated(finished, tmp_path, capsys, damage):
    """Bytes changed anywhere in the newest checkpoint, also only inside its array data (which orbax
    reads back without complaint), are refused by name."""
    run = _copy(finished, tmp_path)
    newest = max((run / "checkpoint").iterdir(), key=lambda p: int(p.name) if p.name.isdigit() else -1)
    if damage == "every file":
        for f in newest.rglob("*"):
            if f.is_file() and f.stat().st_size > 64:
                _flip(f)
    else:
        _flip(_largest_state_array_file(newest))
    steps = sorted(os.listdir(run / "checkpoint"))
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main([str(run)])
    assert exit_info.value.code == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"the newest checkpoint of {run / 'checkpoint'} is damaged: checkpoint {newest.name}" in line, line
    if damage == "one array byte":
        assert "fail their checksum" in line, line
    assert sorted(os.listdir(run / "checkpoint")) == steps  # nothing deleted
    with pytest.raises(ValueError, match="an older one is not evaluated in its place"):
        api.load_policy(str(run))
