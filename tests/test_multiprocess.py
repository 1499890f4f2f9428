"""Several JAX processes on this machine (CPU devices, gloo collectives, a coordinator on the
loopback address): `--distributed` train, evaluate and reproduce, a lost process (at a collective and
inside a checkpoint), and bad launches.

A 2-process x 2-device job gives each run bitwise what a 1-process job on 4 devices gives (every
device holds the same runs either way); against 1 device the runs agree to float rounding (the
batched matmuls round differently), which `test_sharding` checks in one process.
"""

import os
import random
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jcpl_jax import files
from jcpl_jax.running import run_folder

ROOT = os.path.join(os.path.dirname(__file__), "..")
TINY = ["--env", "pendulum", "--method", "jcpl", "--seeds", "4", "--steps", "1200", "--learning-starts", "400",
        "--hidden-sizes", "32", "32", "--batch-size", "32", "--log-every", "100", "--checkpoint-every", "300",
        "--eval-episodes", "2", "--no-tensorboard"]
TIMEOUT = 300  # seconds a launch may take before the test fails (and kills what is left)
# JCPL_PEER_TIMEOUT_S of the launches that kill a process: its loss noticed in seconds, not the
# default 20 (the other launches keep the default: a 2-core machine under the whole suite's load
# must not count a live process lost)
PEER_TIMEOUT = "5"


_PORTS = random.Random(os.getpid())  # each pytest worker draws its own sequence


def _free_port() -> int:
    """A free port below the kernel's ephemeral range: a `bind(0)` port is closed again before the
    coordinator binds it, and until then any socket's ephemeral port may take it (even process 1's
    own source port, a TCP self-connect while process 0 is still starting)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            low = int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        low = 32768  # Linux's default
    for _ in range(100):
        port = _PORTS.randrange(max(1024, low - 12000), low)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        return port
    raise RuntimeError("no free port below the ephemeral range")


def _env(devices: int, **extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COORDINATOR", "JAX_NUM_PROC", "JAX_PROCESS"))}
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}".strip()
    env.update(JAX_PLATFORMS="cpu", XLA_FLAGS=flags, PYTHONFAULTHANDLER="1", **extra)  # SIGABRT: every thread's stack
    env.pop("JCPL_FAULT", None)
    return env


def _launch(command: str, args: list[str], processes: int = 2, env_vars: bool = False,
            faults: dict[int, str] | None = None, cache: Path | None = None,
            delays: dict[int, str] | None = None) -> list[subprocess.Popen]:
    """The README's launch: the same command in each process, with its index (flags, or JAX_* variables);
    `faults` gives process i a JCPL_FAULT (`jcpl_jax.faults`) that kills it, `delays` one that only
    slows it (the peer timeout kept); `cache`: a compilation cache folder instead of the test worker's."""
    port, procs = _free_port(), []
    args = args + (["--compile-cache", str(cache)] if cache else [])
    for i in range(processes):
        if env_vars:
            extra, env = [], _env(2, JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES=str(processes),
                                  JAX_PROCESS_ID=str(i))
        else:
            extra, env = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(processes),
                          "--process-id", str(i)], _env(2)
        if faults:
            env["JCPL_PEER_TIMEOUT_S"] = PEER_TIMEOUT
            if i in faults:
                env["JCPL_FAULT"] = faults[i]
        if delays and i in delays:
            env["JCPL_FAULT"] = delays[i]
        procs.append(subprocess.Popen([sys.executable, "-m", f"jcpl_jax.{command}", *args, "--distributed", *extra],
                                      env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    return procs


def _wait(procs) -> list[tuple[int, str]]:
    """(returncode, stderr) of each process; one that outlives TIMEOUT fails the test with what every
    process had written to stderr, ending with each thread's stack where it hung (a hung job is
    otherwise a bare TimeoutExpired)."""
    out = []
    try:
        for p in procs:
            _, err = p.communicate(timeout=TIMEOUT)
            out.append((p.returncode, err))
    except subprocess.TimeoutExpired:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGABRT)  # PYTHONFAULTHANDLER: the stacks, then the process ends
        errs = [err for _, err in out]
        for p in procs[len(out):]:
            try:
                errs.append(p.communicate(timeout=30)[1])
            except subprocess.TimeoutExpired:
                p.kill()
                errs.append(p.communicate()[1])
        tails = [f"process {i} (exit {p.returncode}): ...{(err or '')[-6000:]}"
                 for i, (p, err) in enumerate(zip(procs, errs))]
        pytest.fail(f"the job outlived {TIMEOUT} s:\n" + "\n".join(tails))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    return out


def _single(command: str, args: list[str]) -> subprocess.CompletedProcess:
    """The same command in one process on 4 devices (the 2 x 2 job's device count)."""
    return subprocess.run([sys.executable, "-m", f"jcpl_jax.{command}", *args], env=_env(4), cwd=ROOT,
                          capture_output=True, text=True, timeout=TIMEOUT)


def _arrays(run, files=("curves.npz", "scores.npz")):
    out = {}
    for name in files:
        with np.load(run / name) as f:
            out.update({f"{name}:{k}": f[k] for k in f.files})
    return out


def _assert_bitwise(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.fixture(scope="module")
def job_cache(tmp_path_factory):
    """The 2-process TINY jobs' own compilation cache (the 1-process reference's programs are others)."""
    return tmp_path_factory.mktemp("mp-cache")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The 1-process job on 4 devices."""
    out = tmp_path_factory.mktemp("mp") / "single"
    proc = _single("train", TINY + ["--out", str(out)])
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out


def test_two_processes_give_each_run_what_one_process_gives(reference, job_cache, tmp_path):
    out = tmp_path / "two"
    # process 1 comes 3 s late to judging the run folder, by when process 0 alone would have written
    # its config and status there: every process judges it before process 0 writes (`parallel.barrier`)
    (rc0, err0), (rc1, err1) = _wait(_launch("train", TINY + ["--out", str(out)], cache=job_cache,
                                             delays={1: "run-folder:SLEEP3"}))
    assert rc0 == 0 and rc1 == 0, err0[-2000:] + err1[-2000:]
    # each process kept its own init, warm-up, learning chunk and evaluator (`program_cache`): the
    # later launches of this config (the lost process's job and its resume, below) load them untraced
    assert len(list((job_cache / "programs").glob("*.pkl"))) == 8
    assert "training return" in err0 and "training return" not in err1  # process 0 alone reports and writes
    assert "[pendulum jcpl]" not in err1  # ... and shows the progress
    assert run_folder.get_status(str(out)) == "finished" and (out / "checkpoint").is_dir()
    _assert_bitwise(_arrays(out), _arrays(reference))  # against 1 device: test_sharding, in one process


def test_a_lost_process_stops_the_job_cleanly_and_it_resumes(reference, job_cache, tmp_path):
    out = tmp_path / "lost"
    # process 1 kills itself as its 4th learning chunk starts, just after the checkpoint of iteration 60
    # (a kill from outside could land inside one of orbax's barriers, which wait 300 s for a lost peer)
    procs = _launch("train", TINY + ["--out", str(out)], env_vars=True,  # the JAX_* variables' launch
                    faults={1: "chunk#4:SIGKILL"}, cache=job_cache)
    (rc0, err0), (rc1, _) = _wait(procs)
    assert rc1 == -signal.SIGKILL and rc0 == 1, err0[-2000:]
    assert sorted(p.name for p in (out / "checkpoint").iterdir()) == ["0", "60"]
    errors = [l for l in err0.splitlines() if "error" in l.lower() and "Gloo" not in l[:6]]
    assert errors[-1].startswith("python -m jcpl_jax.train: error: lost process 1 of the 2-process job")
    assert "Traceback" not in err0 and "Check failure" not in err0
    status = run_folder.read_status(str(out))
    assert status["state"] == "failed" and status["reason"].startswith("lost process 1 of the 2-process job")
    resumed = _wait(_launch("train", ["--resume", str(out)], cache=job_cache))
    assert all(rc == 0 for rc, _ in resumed), resumed[0][1][-2000:] + resumed[1][1][-2000:]
    assert run_folder.get_status(str(out)) == "finished"
    _assert_bitwise(_arrays(out), _arrays(reference))


def test_a_process_lost_inside_a_checkpoint_stops_the_others_within_a_minute(job_cache, tmp_path):
    import time

    out = tmp_path / "lost-saving"
    # process 1 dies while orbax writes the first checkpoint: process 0 waits in one of orbax's
    # barriers, which would wait 300 s; the guard's heartbeat notices the lost peer instead, within
    # the heartbeat's first 10 s and two peer timeouts (5 s) of the death
    start = time.monotonic()
    (rc0, err0), (rc1, _) = _wait(_launch("train", TINY + ["--out", str(out)],
                                          faults={1: "checkpoint-write:SIGKILL"}, cache=job_cache))
    waited = time.monotonic() - start
    assert rc1 == -signal.SIGKILL and rc0 == 1, err0[-2000:]
    assert waited < 60, f"process 0 took {waited:.0f} s to stop"
    assert err0.strip().splitlines()[-1] == ("python -m jcpl_jax.train: error: lost process 1 of the 2-process "
                                             "job (noticed at warm-up, where this process waited for it)")
    status = run_folder.read_status(str(out))
    assert status["state"] == "failed" and status["reason"].startswith("lost process 1 of the 2-process job")
    assert status["reason"].endswith(f"resume with: python -m jcpl_jax.train --resume {out}")
    # process 1 dies just after `manager.save` returns, so orbax's commit of that checkpoint races the
    # kill: left as a temporary folder (which a resume deletes) or, where the commit won, complete
    # (4 of 16 runs on the 2-core CPU); never anything else
    assert [p.name for p in (out / "checkpoint").iterdir()] in (["0.orbax-checkpoint-tmp"], ["0"])


def test_the_guard_stops_for_a_peer_lost_past_the_grace_but_not_for_one_leaving(monkeypatch, tmp_path, capsys):
    from jcpl_jax.running import guard, parallel

    clock, exits = [100.0], []
    monkeypatch.setenv("JCPL_PEER_TIMEOUT_S", "7")  # the grace the guard leaves: 7 s
    monkeypatch.setattr(guard.time, "monotonic", lambda: clock[0])
    monkeypatch.setattr(guard.os, "_exit", exits.append)
    monkeypatch.setattr(files, "stop_writes", lambda wait=True: None)  # process-wide: not in a test
    monkeypatch.setattr(files, "enable_final_writes", lambda: None)
    monkeypatch.setattr(parallel, "lost_processes", lambda: [1])
    monkeypatch.setattr(parallel, "lost_message", lambda lost, detail: f"lost process {lost[0]} ({detail})")
    g = guard.RunGuard(prog="jcpl")  # not entered: no threads, its checks called by hand
    g.track(str(tmp_path))
    monkeypatch.setattr(parallel, "_LEAVING", [True])  # parallel.finish: the peers leave the job
    g._check_peers()
    clock[0] += 2 * 7
    g._check_peers()
    assert exits == [] and run_folder.get_status(str(tmp_path)) == "running"
    parallel._LEAVING[0] = False
    g.set_phase("learning")
    g._check_peers()  # first seen lost
    clock[0] += 7 - 1
    g._check_peers()
    assert exits == []  # the main thread's own failure still has time to report it
    clock[0] += 1
    g._check_peers()
    assert exits == [1]
    assert run_folder.read_status(str(tmp_path))["reason"] == (
        f"lost process 1 (noticed at learning, where this process waited for it); "
        f"resume with: python -m jcpl_jax.train --resume {tmp_path}")
    assert capsys.readouterr().err == "jcpl: error: lost process 1 (noticed at learning, where this process waited for it)\n"


def test_evaluate_distributed_rewrites_the_same_scores(reference, job_cache, tmp_path):
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(reference, run)
    (run / "scores.npz").unlink()
    outcome = _wait(_launch("evaluate", [str(run), "--episodes", "2"], cache=job_cache))
    assert all(rc == 0 for rc, _ in outcome), outcome[0][1][-2000:]
    _assert_bitwise(_arrays(run, ("scores.npz",)), _arrays(reference, ("scores.npz",)))


@pytest.mark.slow
def test_reproduce_distributed(tmp_path):
    args = ["--envs", "pendulum", "--methods", "hidden", "default", "--seeds", "1", "--steps", "1200",
            "--learning-starts", "400", "--episodes", "2", "--hidden-sizes", "32", "32", "--batch-size", "32",
            "--log-every", "200", "--bootstrap-reps", "100", "--workers", "0"]
    outcome = _wait(_launch("reproduce", args + ["--out", str(tmp_path / "two")]))
    assert all(rc == 0 for rc, _ in outcome), outcome[0][1][-2000:] + outcome[1][1][-2000:]
    single = _single("reproduce", args + ["--out", str(tmp_path / "one")])
    assert single.returncode == 0, single.stderr[-2000:]
    two, one = tmp_path / "two" / "pendulum", tmp_path / "one" / "pendulum"
    assert (two / "summary.json").is_file() and (two / "figures" / "violins.png").is_file()
    _assert_bitwise(_arrays(two / "train"), _arrays(one / "train"))
    _assert_bitwise(_arrays(two / "references", ("random.npz",)), _arrays(one / "references", ("random.npz",)))


@pytest.mark.parametrize("args, message", [
    (["--distributed"], "--distributed found no cluster to join"),
    (["--distributed", "--coordinator", "127.0.0.1:1"], "--distributed needs --num-processes"),
    (["--distributed", "--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"],
     "--coordinator must be HOST:PORT"),
    (["--distributed", "--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "7"],
     "--process-id must be in 0..1, got 7"),
    (["--coordinator", "127.0.0.1:1"], "need --distributed"),
])
def test_a_bad_launch_is_one_line(args, message):
    proc = subprocess.run([sys.executable, "-m", "jcpl_jax.train", *args], env=_env(1), cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
