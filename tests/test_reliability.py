"""Checkpoints and bitwise-exact resume, crash-safe status, the non-finite guard, determinism
(SIGKILL and SIGTERM at every phase: test_faults.py)."""

import os
import signal
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jcpl_jax import files, train
from jcpl_jax.config import EncoderConfig, RunConfig, SACConfig
from jcpl_jax.running import sweep as sweep_lib
from jcpl_jax.running import driver, programs, restore, run_folder
from jcpl_jax.running.checkpoint import Checkpointer

# runs of 1200 steps trained, resumed and trained again: their programs compile at XLA's level 1
# (tests/conftest.py)
pytestmark = pytest.mark.optimised


TINY = ["--steps", "1200", "--learning-starts", "400", "--hidden-sizes", "32", "32", "--batch-size", "32",
        "--log-every", "100", "--checkpoint-every", "100", "--eval-episodes", "2", "--seeds", "2"]


def _final(run_dir):
    trainer, sweep, _ = restore.load_run(str(run_dir))
    state = restore.restore_state(trainer, sweep, str(run_dir))
    curves = dict(np.load(run_dir / "curves.npz"))
    scores = dict(np.load(run_dir / "scores.npz"))
    return state, curves, scores


def _assert_bitwise(a, b):
    state_a, curves_a, scores_a = a
    state_b, curves_b, scores_b = b
    for x, y in zip(jax.tree.leaves(state_a), jax.tree.leaves(state_b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for k in curves_a:
        np.testing.assert_array_equal(curves_a[k], curves_b[k], err_msg=k)
    np.testing.assert_array_equal(scores_a["returns"], scores_b["returns"])


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("a") / "run"
    assert train.main(TINY + ["--out", str(out)]) == 0
    return out


def test_checkpoints_keep_the_last_two_and_the_run_is_finished(uninterrupted):
    steps = Checkpointer(str(uninterrupted / "checkpoint")).all_steps()
    assert steps == [140, 160]  # learning iterations done; the final one last
    assert run_folder.get_status(str(uninterrupted)) == "finished"


def test_a_checkpoint_written_in_the_background_holds_what_it_was_given(tmp_path):
    """Checkpointer.save(wait=False) returns before the write ends while the driver donates the state
    to the next program and fills its records in place: what is restored is what was saved."""
    state = {"w": jnp.arange(4_000_000, dtype=jnp.float32), "k": jnp.arange(6, dtype=jnp.uint32)}
    records = {"r": np.arange(4_000_000, dtype=np.float32)}
    saved_state, saved_records = jax.device_get(state), {"r": records["r"].copy()}
    checkpointer = Checkpointer(str(tmp_path / "checkpoint"))
    checkpointer.save(1, state, records, {"step": 1}, wait=False)
    records["r"][:] = -1.0  # the driver writes the next chunk's metrics into the same arrays at once
    step = jax.jit(lambda t: jax.tree.map(lambda x: x + 1, t), donate_argnums=0)
    state = step(state)  # the saved device buffers are donated (deleted where the backend donates)
    checkpointer.save(2, state, records, {"step": 2}, wait=False)
    checkpointer.wait()
    assert checkpointer.all_steps() == [1, 2]
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=jax.sharding.SingleDeviceSharding(
        jax.local_devices()[0])), saved_state)
    got_state, got_records, meta = checkpointer.restore(1, abstract, jax.eval_shape(lambda: saved_records))
    assert meta == {"step": 1}
    same = lambda a, b: all(np.array_equal(np.asarray(x), np.asarray(y))
                            for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))
    assert same(saved_state, got_state) and same(saved_records, got_records)
    got_state, got_records, _ = checkpointer.restore(2, abstract, jax.eval_shape(lambda: saved_records))
    assert same(jax.tree.map(lambda x: x + 1, saved_state), got_state)
    assert (np.asarray(got_records["r"]) == -1.0).all()


def test_a_sweep_checkpoint_is_a_few_packed_arrays_and_refuses_another_layout(uninterrupted, tmp_path):
    """Orbax's cost is per array: a sweep's ~120 state leaves are saved as one array per (dtype,
    leading size); a tree of the same packed sizes but another layout is refused, not unpacked wrongly."""
    import json

    step = max(Checkpointer(str(uninterrupted / "checkpoint")).all_steps())
    with open(uninterrupted / "checkpoint" / str(step) / "state" / "_METADATA") as f:
        arrays = json.load(f)["tree_metadata"]
    trainer, sweep, _ = restore.load_run(str(uninterrupted))
    leaves = jax.tree.leaves(restore.restore_state(trainer, sweep, str(uninterrupted)))
    assert len(leaves) > 100 and len(arrays) == len({(x.dtype, x.shape[0]) for x in leaves}) <= 6, sorted(arrays)

    checkpointer = Checkpointer(str(tmp_path / "checkpoint"))
    records = {"r": np.zeros((2, 4), np.float32)}
    checkpointer.save(1, {"a": jnp.ones((2, 3)), "b": jnp.zeros((2, 5))}, records, {"step": 1})
    swapped = {"a": jax.ShapeDtypeStruct((2, 5), jnp.float32), "b": jax.ShapeDtypeStruct((2, 3), jnp.float32)}
    with pytest.raises(ValueError, match="Structure mismatch"):
        checkpointer.restore(1, swapped, jax.eval_shape(lambda: records))


def test_same_seed_same_numbers(uninterrupted, tmp_path):
    out = tmp_path / "again"
    assert train.main(TINY + ["--out", str(out)]) == 0
    _assert_bitwise(_final(uninterrupted), _final(out))


def test_sigint_then_resume_is_bitwise_identical(uninterrupted, tmp_path):
    out = tmp_path / "interrupted"
    ckpt = out / "checkpoint"

    def interrupt_after_a_checkpoint():
        while not (ckpt.exists() and any(p.name.isdigit() and int(p.name) >= 60 for p in ckpt.iterdir())):
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=interrupt_after_a_checkpoint, daemon=True).start()
    assert train.main(TINY + ["--out", str(out)]) == 128 + signal.SIGINT
    status = (out / "status").read_text()
    assert status.startswith("failed: interrupted by SIGINT") and f"--resume {out}" in status
    assert not (out / "scores.npz").exists()
    assert train.main(["--resume", str(out)]) == 0
    _assert_bitwise(_final(uninterrupted), _final(out))


def test_resume_with_another_config_names_the_fields(uninterrupted, capsys):
    before = (uninterrupted / "curves.npz").stat().st_mtime_ns
    with pytest.raises(SystemExit) as e:
        train.main(["--resume", str(uninterrupted), "--steps", "5000", "--tau", "0.01"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "steps (saved 1200, given 5000)" in err and "tau (saved 0.005, given 0.01)" in err
    assert (uninterrupted / "curves.npz").stat().st_mtime_ns == before


@pytest.mark.parametrize("damage", ["garbage files", "one array byte"])
def test_a_damaged_newest_checkpoint_falls_back_to_the_one_before(uninterrupted, tmp_path, capsys, damage):
    import shutil

    run = tmp_path / "damaged"
    shutil.copytree(uninterrupted, run)
    (run / "status").write_text("running\n")
    if damage == "garbage files":
        for f in (run / "checkpoint" / "160").rglob("*"):
            if f.is_file():
                f.write_bytes(b"garbage")
    else:  # inside the array data only, which orbax reads back without complaint
        data = max((run / "checkpoint" / "160" / "state" / "ocdbt.process_0" / "d").iterdir(),
                   key=lambda f: f.stat().st_size)
        raw = bytearray(data.read_bytes())
        raw[len(raw) // 2] ^= 1
        data.write_bytes(bytes(raw))
    assert train.main(["--resume", str(run)]) == 0
    err = capsys.readouterr().err
    assert "checkpoint 160" in err and (damage != "one array byte" or "fail their checksum" in err), err
    _assert_bitwise(_final(uninterrupted), _final(run))


@pytest.mark.parametrize("dtype", ["float32", "int32", "uint32", "uint8", "int8", "bool", "float16", "bfloat16"])
def test_a_checkpoint_digest_is_the_same_on_device_and_host_and_sees_any_changed_word(dtype):
    """`checkpoint.digest` is computed on the device at save and on the host for host arrays; both
    must agree bit for bit, and changing any one item (here each in turn) must change it."""
    from jcpl_jax.running import checkpoint

    rng = np.random.default_rng(0)
    x = np.asarray(jnp.asarray(rng.normal(size=(3, 7)) * 50).astype(dtype))
    host = [int(v) for v in checkpoint.digest(x, np)]
    device = [int(v) for v in jax.jit(lambda v: checkpoint.digest(v, jnp))(jnp.asarray(x))]
    assert host == device
    for i in range(x.size):
        y = x.copy().reshape(-1)
        y.view(np.uint8)[i * y.itemsize] ^= 1  # one bit of item i
        assert [int(v) for v in checkpoint.digest(y.reshape(x.shape), np)] != host, i


def test_non_finite_values_stop_the_sweep_and_name_the_run(tmp_path):
    config = RunConfig(env="pendulum", method="explicit", steps=1200, log_every=100,
                       sac=SACConfig(batch_size=16, learning_starts=400, hidden_sizes=(16, 16)),
                       encoder=EncoderConfig(context_list_size=4))
    sweep = sweep_lib.make_sweep(config, ["explicit"], [0, 1, 2])
    # run 1 feeds its policy a NaN context feature: it diverges from its first learning step on
    bad = jax.tree.map(lambda x: x, sweep.methods)
    sweep.methods = bad.replace(context_scale=bad.context_scale.at[1].set(jnp.nan))
    checkpointer = Checkpointer(str(tmp_path / "checkpoint"))
    with pytest.raises(sweep_lib.NonFiniteError) as err:
        driver.run_sweep(programs.Trainer(config), sweep, progress=False, checkpointer=checkpointer,
                            checkpoint_every=100)
    msg = str(err.value)
    assert "1 of 3 runs" in msg and "run 1 (method explicit, seed 1)" in msg and "by env step 500" in msg
    assert "critic_loss" in msg
    assert checkpointer.all_steps() == [0]  # the warm-up checkpoint, the last good one


def test_a_recorded_non_finite_run_trains_on_without_touching_the_others(tmp_path, capsys):
    """--nonfinite record: the NaN run is named with its first bad step, the other runs end bitwise
    where they end beside a finite run 1, and a resume from a checkpoint after the NaN finds the same step."""
    config = RunConfig(env="pendulum", method="explicit", steps=1200, log_every=100,
                       sac=SACConfig(batch_size=16, learning_starts=400, hidden_sizes=(16, 16)),
                       encoder=EncoderConfig(context_list_size=4))
    trainer = programs.Trainer(config)
    clean = sweep_lib.make_sweep(config, ["explicit"], [0, 1, 2])
    sweep = sweep_lib.make_sweep(config, ["explicit"], [0, 1, 2])
    sweep.methods = sweep.methods.replace(context_scale=sweep.methods.context_scale.at[1].set(jnp.nan))
    checkpointer = Checkpointer(str(tmp_path / "checkpoint"))
    bad = driver.run_sweep(trainer, sweep, progress=False, checkpointer=checkpointer, checkpoint_every=100,
                              nonfinite_mode="record")
    err = capsys.readouterr().err
    assert "warning: non-finite values by env step 500 in run 1 (method explicit, seed 1)" in err
    assert err.count("warning: non-finite") == 1  # named once, when it goes bad
    # the first learning iteration (warm-up 400 steps of 5 envs: iteration 80) ends at env step 405
    np.testing.assert_array_equal(bad.nonfinite_at, [-1, 405, -1])
    assert not np.isfinite(bad.metrics.update.critic_loss[1, -1])
    good = driver.run_sweep(trainer, clean, progress=False, nonfinite_mode="record")
    np.testing.assert_array_equal(good.nonfinite_at, [-1, -1, -1])
    for x, y in zip(jax.tree.leaves(good.metrics), jax.tree.leaves(bad.metrics)):
        np.testing.assert_array_equal(np.asarray(x)[[0, 2]], np.asarray(y)[[0, 2]])
    for x, y in zip(jax.tree.leaves(good.state.agent.params), jax.tree.leaves(bad.state.agent.params)):
        np.testing.assert_array_equal(np.asarray(x)[[0, 2]], np.asarray(y)[[0, 2]])
    middle = min(s for s in checkpointer.all_steps() if s > 0)  # learning iterations done, after the NaN
    resumed = driver.run_sweep(trainer, sweep, progress=False, nonfinite_mode="record",
                                  start=restore.restore_checkpoint(trainer, sweep, checkpointer, middle))
    np.testing.assert_array_equal(resumed.nonfinite_at, bad.nonfinite_at)
    assert "warning: non-finite" not in capsys.readouterr().err  # recorded already, in the checkpoint's records
    with pytest.raises(ValueError, match="nonfinite_mode must be one of stop, record, got 'skip'"):
        driver.run_sweep(trainer, sweep, progress=False, nonfinite_mode="skip")


def test_train_records_a_non_finite_seed_only_when_asked(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("JCPL_FAULT", "nonfinite-run:1")  # seed 1's context feature is NaN
    assert train.main(TINY + ["--method", "explicit", "--out", str(tmp_path / "stop")]) == 3
    assert (tmp_path / "stop" / "status").read_text().startswith("failed: non-finite values by env step")
    out = tmp_path / "record"
    assert train.main(TINY + ["--method", "explicit", "--out", str(out), "--nonfinite", "record"]) == 0
    err = capsys.readouterr().err
    summary = files.read_json(str(out / "summary.json"))
    [bad] = summary["nonfinite"]  # NaN contexts: the warm-up's returns are NaN already
    assert bad["method"] == "explicit" and bad["seed"] == 1 and 0 < bad["env_step"] <= 400
    assert "over 1 seed(s)" in err and "warning: non-finite values in 1 of 2 run(s), left out of the mean: " \
        f"seed 1 by env step {bad['env_step']}" in err
    assert np.all(np.isfinite(summary["eval_return_per_context"]))  # the finite seed's
    assert summary["eval_return_per_run"][1] is None  # not finite: null in the strict JSON
    assert (out / "status").read_text().startswith("finished")


def test_an_ant_sweep_round_trips_through_a_checkpoint(tmp_path):
    """MJX's state holds zero-size arrays (Data.act), which orbax cannot store as they are."""
    config = RunConfig(env="ant", method="jcpl", steps=3000, sac=SACConfig(learning_starts=600))
    trainer = programs.Trainer(config)
    sweep = sweep_lib.for_trainer(config, ["jcpl"], [0, 1], trainer)
    state = trainer.init(*sweep_lib.init_inputs(trainer, sweep))
    assert any(x.size == 0 for x in jax.tree.leaves(state))  # the case this test is about
    records = jax.tree.map(lambda a: np.ones(a.shape, a.dtype), sweep_lib.abstract_records(trainer, 2))
    checkpointer = Checkpointer(str(tmp_path / "checkpoint"))
    checkpointer.save(0, state, records, {"learn_iters_done": 0, "labels": sweep.labels, "seeds": sweep.seeds,
                                          "padding": 0})
    restored = restore.restore_checkpoint(trainer, sweep, checkpointer)
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(restored.state)):
        assert a.shape == b.shape
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(restored.records.iterations.episode_return, records.iterations.episode_return)


def test_a_second_signal_stops_at_once_but_one_delivered_twice_does_not(monkeypatch):
    """In the polled learning phase a first signal waits for the chunk's checkpoint and a second one
    stops at once (raised here: the API's mode); the same signal again within REPEAT_S (`timeout`
    signals its child, then the child's process group) is one request and counts once."""
    from jcpl_jax.running import guard

    monkeypatch.setattr(guard, "REPEAT_S", 0.2)
    g = guard.RunGuard(hard_exit=False)  # not entered: the handler called as the main thread would
    g.phase = "learning"
    g._handle(signal.SIGTERM, None)
    g._handle(signal.SIGTERM, None)  # the repeat: no raise
    assert g.received == signal.SIGTERM and g._handled == 1
    time.sleep(0.3)
    with pytest.raises(guard.Interrupted, match="interrupted by SIGTERM at learning"):
        g._handle(signal.SIGTERM, None)


@pytest.mark.parametrize("phase, stops", [("writing files", True), ("learning", False)])
def test_a_stopping_signal_lets_no_new_write_start_before_the_watchdog_wakes(monkeypatch, phase, stops):
    """A SIGTERM while scores.npz is written: the main thread must not go on to write the rest and
    mark the run finished before the watchdog thread marks it failed (seen once in CI). A first
    signal in the polled learning phase stops nothing: the driver checkpoints at the chunk's end."""
    from jcpl_jax.running import guard

    monkeypatch.setattr(files, "_STOPPING", [False])
    g = guard.RunGuard()  # not entered: no watchdog, the handler called as the main thread would
    g.phase = phase
    g.received = signal.SIGTERM  # the watchdog may read the signal's byte before the handler runs
    with files.critical():  # the write the signal lands in
        g._handle(signal.SIGTERM, None)
    wrote = threading.Event()

    def write():
        with files.critical():
            wrote.set()

    t = threading.Thread(target=write, daemon=True)
    t.start()
    t.join(0.5)
    assert wrote.is_set() == (not stops)
    with files._CRITICAL:  # let the blocked thread go
        files._STOPPING[0] = False
        files._CRITICAL.notify_all()
    t.join(2)
    assert wrote.is_set()
