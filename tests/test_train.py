"""The training loop and its CLI: sweeps equal single runs, one trace per program, bad input."""

import json
import os

import jax
import numpy as np
import pytest

from jcpl_jax import envs, train
from jcpl_jax.config import EncoderConfig, RunConfig, SACConfig
from jcpl_jax.algorithm import loop
from jcpl_jax.measures import metrics
from jcpl_jax.running import sweep as sweep_lib
from jcpl_jax.running import driver, programs, restore


TINY = RunConfig(env="pendulum", method="jcpl", steps=500, log_every=100,
                 sac=SACConfig(batch_size=16, learning_starts=200, hidden_sizes=(16, 16)),
                 encoder=EncoderConfig(context_list_size=4))


_TRAINERS = {}


def _run(config, names, seeds, static=True):
    """Trains a sweep; trainers (and so their compiled programs) are shared between tests."""
    key = (config, tuple(names) if static else None, len(seeds))
    if key not in _TRAINERS:
        method = sweep_lib.specialised(sweep_lib.make_sweep(config, names, seeds[:1])) if static else None
        _TRAINERS[key] = programs.Trainer(config, static_method=method)
    trainer = _TRAINERS[key]
    sweep = sweep_lib.for_trainer(config, names, seeds, trainer)
    return trainer, sweep, driver.run_sweep(trainer, sweep, progress=False)


def test_budget_matches_the_paper():
    b = loop.make_budget(RunConfig(env="pendulum"), envs.make("pendulum").contexts)
    assert (b.num_envs, b.num_partitions, b.warmup_iters, b.learn_iters) == (5, 5, 1000, 5000)
    assert b.env_steps == 30_000 and b.updates == 25_000 and b.capacity == 6000
    b = loop.make_budget(RunConfig(env="ant"), envs.make("ant").contexts)
    assert b.num_envs == 6 and b.warmup_iters == 834 and b.env_steps == 30_000


def test_sweep_of_two_equals_two_single_runs():
    _, _, sweep = _run(TINY, ["jcpl"], [0, 1])
    for i, seed in enumerate([0, 1]):
        _, _, single = _run(TINY, ["jcpl"], [seed])
        for field in ("episode_return", "episode_done"):
            np.testing.assert_allclose(getattr(sweep.metrics, field)[i], getattr(single.metrics, field)[0],
                                       rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(sweep.metrics.update.critic_loss[i], single.metrics.update.critic_loss[0],
                                   rtol=1e-3, atol=1e-4)
    # the seeds really differ
    assert not np.allclose(sweep.metrics.update.critic_loss[0], sweep.metrics.update.critic_loss[1])


def test_mixed_method_sweep_equals_specialised_runs():
    """One traced program for several methods gives each run what its own program gives (the
    programs of test_api.py's `trained` and test_sharding.py's one device, which load them)."""
    _, _, mixed = _run(TINY, ["hidden", "jcpl", "predictive"], [3, 4], static=False)
    for i, name in enumerate(["hidden", "jcpl", "predictive"]):
        _, _, own = _run(TINY, [name], [3, 4])
        np.testing.assert_allclose(mixed.metrics.update.critic_loss[2 * i:2 * i + 2], own.metrics.update.critic_loss,
                                   rtol=1e-3, atol=1e-4, err_msg=name)


@pytest.mark.traces
def test_each_program_is_traced_once_and_the_actor_branch_is_a_real_cond():
    config = RunConfig(**{**TINY.__dict__, "log_every": 50})  # several chunks
    trainer, _, result = _run(config, ["jcpl"], [0])
    _run(config, ["jcpl"], [1])  # a second sweep of the same shape reuses the programs
    assert trainer.budget.learn_iters > 3 * trainer.budget.chunk_iters
    # the iteration is traced once, in the loop (its metrics' buffers are built, not traced for)
    # and the env step once, for both programs (`start_compiling` traces it before they do)
    assert trainer.traces == {"warmup": 1, "learn_chunk": 1, "learn_iteration": 1, "env_step": 1}
    one = jax.eval_shape(jax.vmap(lambda s: trainer.loop.learn_iteration(s, np.int32(0))[1]), result.state)
    _, chunk = jax.eval_shape(trainer.learn_chunk, result.state, np.int32(0), np.int32(1))
    assert jax.tree.map(lambda x: (x.shape[2:], x.dtype), chunk) == jax.tree.map(lambda x: (x.shape[1:], x.dtype), one)
    # under vmap a batched predicate would have become a select of both branches; and the actor
    # step is the program's only cond: one around each iteration (to skip the last chunk's tail)
    # cost 8-9% of the updates/s on an H100
    jaxpr = str(jax.make_jaxpr(trainer.learn_chunk)(result.state, np.int32(0), np.int32(1)))
    assert jaxpr.count("cond[") == 1 and jaxpr.count("while[") == 1, jaxpr.count("cond[")


def test_grouped_updates_have_no_cond_and_equal_a_cond_per_update(monkeypatch):
    """MountainCar's 6 updates per iteration (policy frequency 2) take their actor steps at places
    known when tracing: the learning chunk has no `cond`, and its runs are those of a `lax.cond`
    per update (the layout CartPole's and Pendulum's 5 updates keep): to the bit at XLA's default
    optimisation level (3000 steps of Pendulum and MountainCar: every curve, score and latent), to
    the last bits of a metric here (the tests compile at level 0)."""
    config = RunConfig(**{**TINY.__dict__, "env": "mountaincar", "steps": 600, "log_every": 120})

    def train():
        method = sweep_lib.specialised(sweep_lib.make_sweep(config, ["jcpl"], [0]))
        trainer = programs.Trainer(config, static_method=method)
        sweep = sweep_lib.for_trainer(config, ["jcpl"], [0, 1], trainer)
        result = driver.run_sweep(trainer, sweep, progress=False)
        jaxpr = str(jax.make_jaxpr(trainer.learn_chunk)(result.state, np.int32(0), np.int32(1)))
        return trainer, result, jaxpr.count("cond[")

    trainer, grouped, conds = train()
    assert trainer.budget.updates_per_iter == 6 and conds == 0
    monkeypatch.setattr(loop, "GROUPED_UPDATES", False)
    _, per_update, conds = train()
    assert conds == 1
    # every iteration took 3 updates' actor steps, 2 each (the policy frequency)
    np.testing.assert_array_equal(grouped.metrics.update.actor_steps[:, trainer.budget.warmup_iters:], 6)
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(grouped.metrics), jax.tree.leaves(per_update.metrics)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=jax.tree_util.keystr(path))


def test_cpu_programs_compile_without_ynnpack_fusions_unless_asked(monkeypatch):
    """xla_options: the trainer's compile path turns XLA's YNNPACK fusions off on the CPU (measured
    faster), and JCPL_XLA_DEFAULTS=1 gives XLA's defaults back."""
    from jcpl_jax.running import xla_options

    f = jax.jit(lambda a, b: jax.nn.relu(a @ b + 1.0))
    a = np.ones((256, 256), np.float32)
    assert xla_options.compiler_options() == {"xla_cpu_experimental_ynn_fusion_type": ""}
    assert "__ynn_fusion" not in xla_options.compile(f, a, a).as_text()  # the fusion kind, not this test's name
    trainer, _, _ = _run(TINY, ["hidden"], [0])  # the programs a sweep runs compile the same way
    learn = [f.result() for key, f in trainer._compiled.items() if key[0] == "learn_chunk"]
    assert learn and all("__ynn_fusion" not in c.as_text() for c in learn)
    monkeypatch.setenv("JCPL_XLA_DEFAULTS", "1")
    assert xla_options.compiler_options() is None
    assert "__ynn_fusion" in xla_options.compile(f, a, a).as_text()


def test_a_cpu_opt_level_is_an_option_of_the_sweeps_compiles_alone(monkeypatch):
    """JCPL_CPU_OPT_LEVEL (xla_options.cpu_level): XLA's optimisation level for the sweeps' programs,
    passed to their compiles as an option XLA takes; unset, the process's level (XLA_FLAGS')."""
    from jcpl_jax.running import xla_options

    monkeypatch.delenv("JCPL_CPU_OPT_LEVEL", raising=False)
    base = xla_options.compiler_options()
    assert "xla_backend_optimization_level" not in base
    monkeypatch.setenv("JCPL_CPU_OPT_LEVEL", "1")
    assert xla_options.compiler_options() == {**base, "xla_backend_optimization_level": 1}
    f = jax.jit(lambda x: 2.0 * jax.numpy.tanh(x))
    assert float(xla_options.compile(f, np.float32(0.5))(np.float32(0.5))) == pytest.approx(2 * np.tanh(0.5))
    monkeypatch.setenv("JCPL_CPU_OPT_LEVEL", "fast")
    with pytest.raises(ValueError, match="JCPL_CPU_OPT_LEVEL must be an XLA optimisation level from 0 to 3, got 'fast'"):
        xla_options.compiler_options()


def test_threefry_kernel_only_in_init_and_the_evaluator_and_off_when_asked(monkeypatch):
    """xla_options.lowering: by default threefry is one GPU kernel in init and the evaluator, never in
    the warm-up and learning chunk (which share the env step's trace); JCPL_THREEFRY_KERNEL=off or
    JCPL_XLA_DEFAULTS=1 keeps XLA's ops everywhere."""
    from jcpl_jax.running import xla_options

    f = jax.jit(lambda k: jax.random.uniform(k, (8,)))

    def kernel_on_gpu(one_shot: bool) -> bool:  # the StableHLO a GPU gets (JAX lowers for CUDA without one)
        with xla_options.lowering(one_shot):
            text = f.trace(jax.random.PRNGKey(0)).lower(lowering_platforms=("cuda",)).as_text()
        assert "threefry2x32" in text  # XLA's ops (a call of that name) or the kernel
        return "custom_call @cu_threefry2x32" in text
    monkeypatch.delenv("JCPL_THREEFRY_KERNEL", raising=False)
    assert kernel_on_gpu(True) and not kernel_on_gpu(False)  # the default
    monkeypatch.setenv("JCPL_THREEFRY_KERNEL", "off")
    assert not kernel_on_gpu(True)
    monkeypatch.setenv("JCPL_THREEFRY_KERNEL", "one-shot")
    monkeypatch.setenv("JCPL_XLA_DEFAULTS", "1")
    assert not kernel_on_gpu(True)
    monkeypatch.delenv("JCPL_XLA_DEFAULTS")
    assert kernel_on_gpu(True)
    seen, real = {}, xla_options.compile

    def compile_and_record(jitted, *args, one_shot=False):  # jitted: a jit function, or init's trace
        seen[getattr(jitted, "fun_name", None) or jitted.__name__] = one_shot
        return real(jitted, *args, one_shot=one_shot)
    monkeypatch.setattr(xla_options, "compile", compile_and_record)
    trainer = programs.Trainer(TINY, static_method=sweep_lib.specialised(sweep_lib.make_sweep(TINY, ["jcpl"], [0])))
    sweep = sweep_lib.for_trainer(TINY, ["jcpl"], [0], trainer)
    [future.result() for future in trainer.start_compiling(sweep_lib.init_inputs(trainer, sweep), 1).values()]
    assert seen == {"init": True, "warmup": False, "learn_chunk": False, "evaluate": True}
    assert trainer.traces["env_step"] == 1  # the warm-up and the learning chunk share one trace
    monkeypatch.setenv("JCPL_THREEFRY_KERNEL", "all")
    with pytest.raises(ValueError, match="JCPL_THREEFRY_KERNEL.*'all'"):
        xla_options.lowering(True)


def test_episodes_and_curves_have_the_right_shape():
    trainer, _, result = _run(TINY, ["hidden"], [0])
    b = trainer.budget
    assert result.metrics.episode_done.shape == (1, b.iterations, b.num_envs)
    # pendulum episodes are 200 steps: each instance ends one every 200 iterations
    assert int(result.metrics.episode_done.sum()) == b.num_envs * (b.iterations // 200)
    assert np.all(result.metrics.episode_length[result.metrics.episode_done] == 200)


@pytest.mark.slow
@pytest.mark.optimised  # 15 000 steps
def test_sac_learns_pendulum_at_the_default_context():
    """15 000 steps (5 000 of them random) of SAC at l = 1 m leave a policy that swings up and holds
    (random actions score ~-1200). 64x64 networks, not the defaults' 256x256: on the 2-core CPU
    the defaults took 144 s to a final return of -131.5, these 37 s to -132.5,
    -132.5 and -135.0 for seeds 0, 1, 2; 10 000 steps still gave -98 to -172."""
    config = RunConfig(env="pendulum", method="default", steps=15_000, eval_episodes=0,
                       sac=SACConfig(hidden_sizes=(64, 64)))
    _, _, result = _run(config, ["default"], [0])
    final = metrics.final_return(result.metrics)[0]
    assert final > -400, final


# ---- CLI -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("argv, message", [
    (["--env", "humanoid"], "unknown environment 'humanoid'"),
    (["--method", "oracle"], "unknown method 'oracle'"),
    (["--steps", "5000"], "must exceed the warm-up"),
    (["--steps", "abc"], "not an integer: 'abc'"),
    (["--seeds", "0"], "--seeds must be positive, got 0"),
    (["--batch-size", "-3"], "--batch-size must be positive"),
    (["--num-envs", "7"], "multiple of |C_train| = 5"),
    (["--encoder-grad", "value"], "invalid choice: 'value'"),
    (["--hidden-sizes", "0"], "must be a positive integer"),
])
def test_cli_rejects_bad_input_in_one_line(tmp_path, capsys, argv, message):
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_info:
        train.main(argv + ["--out", str(out)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()


def test_cli_help_documents_every_flag_with_its_default(capsys):
    with pytest.raises(SystemExit):
        train.main(["--help"])
    text = capsys.readouterr().out
    for flag in ("--env", "--method", "--seeds", "--steps", "--num-envs", "--updates-per-step", "--seed",
                 "--encoder-grad", "--predictive-variant", "--explicit-context", "--batch-size",
                 "--context-list-size", "--actor-lr"):
        assert flag in text
    assert "(default: 30000)" in text and "(default: jcpl)" in text


def test_cli_writes_a_run_folder_and_ends_with_its_zero_shot_result(tmp_path, capsys):
    out = tmp_path / "run"
    # TINY's sweep of two (`test_sweep_of_two_equals_two_single_runs`): its programs are loaded
    argv = ["--steps", "500", "--learning-starts", "200", "--batch-size", "16", "--hidden-sizes", "16", "16",
            "--log-every", "100", "--context-list-size", "4", "--seeds", "2", "--out", str(out),
            "--eval-episodes", "2"]
    capsys.readouterr()
    assert train.main(argv) == 0
    assert sorted(os.listdir(out)) == [".lock", "checkpoint", "config.json", "curves.npz", "latents.npz", "manifest.json",
                                       "scores.npz", "status", "summary.json", "tensorboard"]
    printed, err = capsys.readouterr()
    assert "training return: n/a (no training episode ended" in err  # 500 steps: no 200-step episode ends late
    returns = np.load(out / "scores.npz")["returns"]  # [runs, contexts, episodes]
    interp = np.load(out / "scores.npz")["interpolation"]
    lines = printed.strip().splitlines()
    assert lines[0].startswith("zero-shot return on C_eval (pendulum: 4 interpolation + 6 extrapolation contexts, "
                               "2 seed(s) x 2 episode(s) each): IQM [95% CI over seeds x episodes]")
    assert lines[1].split() == ["method", "interpolation", "extrapolation", "all"]
    row = lines[2].split()
    assert row[0] == "jcpl" and lines[-1] == f"files: {out} (scores.npz: every return; summary.json; curves.npz)"
    for column, mask in ((1, interp), (4, ~interp), (7, np.ones_like(interp))):
        assert row[column] == f"{metrics.iqm(returns[:, mask]):.1f}"
    assert (out / "status").read_text().splitlines()[0] == "finished"
    config = json.load(open(out / "config.json"))
    assert config["seeds"] == [0, 1] and config["config"]["sac"]["batch_size"] == 16
    curves = np.load(out / "curves.npz")
    assert curves["episode_return"].shape == (2, 5) and curves["step"].tolist() == [100, 200, 300, 400, 500]
    summary = json.load(open(out / "summary.json"))
    assert summary["env_steps_per_run"] == 500 and len(summary["final_return_per_run"]) == 2


def test_the_zero_shot_table_leaves_out_the_runs_that_went_non_finite(tmp_path):
    from jcpl_jax import files
    from jcpl_jax.measures import zero_shot

    rng = np.random.default_rng(0)
    returns = rng.normal(-500, 50, size=(4, 3, 2))
    returns[1] = 1e6  # what a run that went NaN might have scored: left out
    np.savez(tmp_path / "scores.npz", returns=returns, methods=np.array(["jcpl", "jcpl", "hidden", "hidden"]),
             seeds=np.array([0, 1, 0, 1]), interpolation=np.array([True, False, False]), env=np.array("pendulum"),
             episodes=np.int64(2))
    files.write_json(str(tmp_path / "summary.json"), {"nonfinite": [{"method": "jcpl", "seed": 1, "env_step": 800}]})
    rows = {line.split()[0]: line.split() for line in zero_shot.table(str(tmp_path)).splitlines()[2:4]}
    assert rows["jcpl"][7] == f"{metrics.iqm(returns[0]):.1f}" and rows["hidden"][7] == f"{metrics.iqm(returns[2:]):.1f}"
    assert rows["jcpl"][1] == f"{metrics.iqm(returns[0, 0]):.1f}"


def test_two_phase_predictive_fits_psi_and_d_in_the_warmup_then_freezes_them(tmp_path):
    """The paper's predictive identification (section 3.1): psi and D learn the prediction task on
    the warm-up transitions, then stay fixed while the policy learns."""
    from jcpl_jax.algorithm import agent as agent_lib
    from jcpl_jax.algorithm import buffer as replay
    from jcpl_jax.running.checkpoint import Checkpointer

    config = RunConfig(**{**TINY.__dict__, "method": "predictive",
                          "encoder": EncoderConfig(context_list_size=4, identification_steps=400)})
    assert config.predictive_variant == "two-phase"  # the default
    trainer, sweep, _ = _run(config, ["predictive"], [0])  # compiles the programs
    fresh = trainer.init(*sweep_lib.init_inputs(trainer, sweep)).agent.params
    checkpointer = Checkpointer(str(tmp_path / "checkpoint"))
    result = driver.run_sweep(trainer, sweep, progress=False, checkpointer=checkpointer)
    after_warmup = restore.restore_checkpoint(trainer, sweep, checkpointer, step=0)
    assert checkpointer.all_steps() == [0, trainer.budget.learn_iters]
    warm, final = after_warmup.state.agent.params, result.state.agent.params
    for name in ("encoder", "predictor"):
        moved = [not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(getattr(fresh, name)),
                                                         jax.tree.leaves(getattr(warm, name)))]
        assert all(moved), f"{name} was not fitted in the warm-up"
        for a, b in zip(jax.tree.leaves(getattr(warm, name)), jax.tree.leaves(getattr(final, name))):
            np.testing.assert_array_equal(a, b, err_msg=f"{name} moved after the warm-up")
    assert not np.array_equal(warm.actor["params"]["MLP_0"]["Dense_0"]["kernel"],
                              final.actor["params"]["MLP_0"]["Dense_0"]["kernel"])  # the policy learned
    # the prediction loss on the warm-up transitions fell: the fit's own curve and a fresh batch
    loss = result.identification_loss[0]
    assert loss.shape == (400,) and loss[-100:].mean() < 0.95 * loss[:100].mean()  # ~0.85 here
    buf = jax.tree.map(lambda x: x[0], after_warmup.state.buffer)
    batch, partition = replay.sample(buf, jax.random.PRNGKey(7), 256)
    lists, valid = replay.sample_context(buf, jax.random.PRNGKey(8), partition, 4)
    predictor_loss = agent_lib.make_losses(trainer.agent).predictor
    first = jax.tree.map(lambda x: x[0], fresh)
    fitted = jax.tree.map(lambda x: x[0], warm)
    before = predictor_loss(first.predictor, first.encoder, batch, lists, valid, 0.0)
    after = predictor_loss(fitted.predictor, fitted.encoder, batch, lists, valid, 0.0)
    assert after < before, (before, after)
    curves = metrics.identification_curve(result.identification_loss)
    assert curves["identification_loss"].shape == (1, 4) and curves["identification_step"].tolist() == [100, 200, 300, 400]


def test_encoder_norm_standardises_psis_input_by_the_warmup_transitions_then_holds_it(tmp_path):
    """`--encoder-norm warmup --encoder-input delta`: after the warm-up psi's input scaling is the
    mean and std of (s, a, s' - s) over every stored warm-up transition; training moves psi's layers
    but never that scaling. The paper's encoder has no scaling parameters at all."""
    from jcpl_jax.running.checkpoint import Checkpointer

    config = RunConfig(**{**TINY.__dict__, "encoder": EncoderConfig(
        context_list_size=4, encoder_input="delta", encoder_norm="warmup")})
    trainer, sweep, _ = _run(config, ["jcpl"], [0])
    checkpointer = Checkpointer(str(tmp_path / "checkpoint"))
    result = driver.run_sweep(trainer, sweep, progress=False, checkpointer=checkpointer)
    warm = restore.restore_checkpoint(trainer, sweep, checkpointer, step=0).state
    buffer = jax.tree.map(lambda x: np.asarray(x[0]), warm.buffer)
    data = buffer.data
    filled = np.arange(buffer.capacity)[None, :] < buffer.count[:, None]
    inputs = np.concatenate([data.obs, data.action, data.next_obs - data.obs], -1)[filled]  # (M, 2d + |A|)
    assert len(inputs) == trainer.budget.warmup_iters * trainer.budget.num_envs
    norm = jax.tree.map(lambda x: np.asarray(x[0]), warm.agent.params.encoder)["params"]["norm"]
    np.testing.assert_allclose(norm["shift"], inputs.mean(0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(norm["scale"], inputs.std(0), rtol=1e-4)
    final = jax.tree.map(lambda x: np.asarray(x[0]), result.state.agent.params.encoder)["params"]
    for name in ("shift", "scale"):
        np.testing.assert_array_equal(final["norm"][name], norm[name])
    trained = jax.tree.map(lambda x: np.asarray(x[0]), warm.agent.params.encoder)["params"]
    assert not np.array_equal(final["hidden_0"]["kernel"], trained["hidden_0"]["kernel"])  # psi learned
    paper = programs.Trainer(TINY).init(*sweep_lib.init_inputs(trainer, sweep)).agent.params.encoder
    assert set(paper["params"]) == {"hidden_0", "hidden_1", "out"}


UNSTABLE = ["--env", "pendulum", "--method", "hidden", "--steps", "2000", "--learning-starts", "200",
            "--hidden-sizes", "32", "32", "--batch-size", "32", "--log-every", "100", "--eval-episodes", "0",
            "--seeds", "2", "--critic-lr", "0.1", "--tau", "1.0"]  # no target smoothing, a huge step


def test_a_diverging_run_is_flagged_and_goes_on(tmp_path, capsys):
    out = tmp_path / "unstable"
    assert train.main(UNSTABLE + ["--out", str(out)]) == 0
    summary = json.load(open(out / "summary.json"))
    assert [d["seed"] for d in summary["diverged"]] == [0, 1]
    assert all(200 < d["env_step"] <= 2000 and d["method"] == "hidden" for d in summary["diverged"])
    err = capsys.readouterr().err
    assert "Q diverged in" in err and "warning: Q diverged in 2 of 2 run(s)" in err
    q = np.load(out / "curves.npz")["q"]
    assert np.nanmax(np.abs(q)) > 1627  # the bound of Pendulum's rewards, 16.27 / (1 - 0.99)


def test_stop_on_divergence_stops_and_keeps_the_checkpoint(tmp_path):
    out = tmp_path / "stopped"
    assert train.main(UNSTABLE + ["--out", str(out), "--stop-on-divergence"]) == 4
    status = (out / "status").read_text()
    assert status.startswith("failed: Q left the bound") and "seed 0" in status
    assert (out / "checkpoint").is_dir() and not (out / "summary.json").exists()


def test_a_stable_run_is_not_flagged(tmp_path):
    _, _, result = _run(TINY, ["jcpl"], [0])
    assert np.all(result.diverged_at == -1)


@pytest.mark.parametrize("label, logs_predictor", [("hidden", False), ("jcpl", False), ("predictive", False),
                                                   ("predictive-concurrent", True), ("predictive-code", True)])
def test_a_run_logs_the_predictor_loss_only_where_its_method_trains_the_predictor(label, logs_predictor):
    from jcpl_jax.running import tensorboard

    assert ("loss/predictor" in tensorboard.series(label, RunConfig(env="pendulum"))) == logs_predictor


def test_wandb_logs_into_the_run_folder_without_deprecation_warnings(tmp_path, monkeypatch, capfd):
    import warnings

    from jcpl_jax.running import tensorboard

    run, elsewhere = tmp_path / "run", tmp_path / "cwd"
    run.mkdir()
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    monkeypatch.setenv("WANDB_MODE", "offline")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        logger = tensorboard.SweepLogger(None, ["hidden"], [0], RunConfig(env="pendulum"), wandb_project="jcpl-test",
                                         wandb_dir=str(run))
        logger.close()
    out, err = capfd.readouterr()
    assert list((run / "wandb").glob("offline-run-*")) and not (elsewhere / "wandb").exists()
    assert "deprecat" not in (out + err).lower(), out + err
    assert not [w for w in caught if issubclass(w.category, DeprecationWarning) and "wandb" in str(w.filename)]


def test_tensorboard_has_one_series_per_run_at_every_chunk(tmp_path):
    from jcpl_jax.running import tensorboard

    out = tmp_path / "run"
    argv = ["--steps", "1400", "--learning-starts", "200", "--batch-size", "16", "--hidden-sizes", "16", "16",
            "--log-every", "200", "--seeds", "2", "--out", str(out), "--eval-episodes", "0", "--method", "hidden"]
    assert train.main(argv) == 0
    scalars = tensorboard.read_scalars(str(out / "tensorboard"))
    assert sorted(scalars) == ["hidden-seed0", "hidden-seed1"]
    chunks = [400, 600, 800, 1000, 1200, 1400]  # env steps at each chunk boundary after the warm-up
    for run in scalars.values():
        assert [s for s, _ in run["loss/critic"]] == chunks
        assert {"loss/actor", "loss/alpha", "q", "alpha", "entropy"} <= set(run)
        assert "loss/predictor" not in run  # hidden has no predictor: the series is not logged, not logged as 0
        assert [s for s, _ in run["episode_return"]] == [1000]  # 5 instances end a 200-step episode at 1000
    curves = np.load(out / "curves.npz")
    # the same numbers as curves.npz where a window and a chunk coincide (both 200 env steps)
    np.testing.assert_allclose([v for _, v in scalars["hidden-seed1"]["loss/critic"]],
                               curves["critic_loss"][1, 1:], rtol=1e-5)
    # the config as hparams, read back by TensorBoard itself, from the run's one event file
    from tensorboard.backend.event_processing import event_accumulator
    from tensorboard.plugins.hparams import metadata, plugin_data_pb2

    run_dir = out / "tensorboard" / "hidden-seed1"
    assert len(list(run_dir.iterdir())) == 1
    events = event_accumulator.EventAccumulator(str(run_dir))
    events.Reload()
    content = events.PluginTagToContent(metadata.PLUGIN_NAME)
    start = plugin_data_pb2.HParamsPluginData.FromString(content[metadata.SESSION_START_INFO_TAG])
    hparams = start.session_start_info.hparams
    assert hparams["method"].string_value == "hidden" and hparams["seed"].number_value == 1
    assert hparams["steps"].number_value == 1400 and hparams["sac.batch_size"].number_value == 16
    experiment = plugin_data_pb2.HParamsPluginData.FromString(content[metadata.EXPERIMENT_TAG]).experiment
    assert [m.name.tag for m in experiment.metric_infos] == ["episode_return"]
    # --no-tensorboard writes none: tests/test_faults.py's runs, which all pass it
