"""Algorithm 2: latent 0 first, the episode's own transitions only, h with replacement after that."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jcpl_jax.config import EncoderConfig, RunConfig, SACConfig
from jcpl_jax.algorithm import evaluation, methods, networks
from jcpl_jax.running import sweep as sweep_lib
from jcpl_jax.running import driver, evaluate_runs, programs


# test_train.py's TINY: its sweep of two jcpl seeds builds the programs these sweeps load
CONFIG = RunConfig(env="pendulum", method="jcpl", steps=500, log_every=100, eval_episodes=2,
                   sac=SACConfig(batch_size=16, learning_starts=200, hidden_sizes=(16, 16)),
                   encoder=EncoderConfig(context_list_size=4))


class Trained(NamedTuple):
    trainer: programs.Trainer
    sweep: sweep_lib.Sweep
    state: object  # the sweep's RunState after training


@pytest.fixture(scope="module")
def trained() -> Trained:
    """CONFIG's sweep of jcpl x 2 seeds, in the programs `train_sweep` gives it (specialised to jcpl:
    the interventions test's `train_sweep` of the same sweep loads them)."""
    method = sweep_lib.specialised(sweep_lib.make_sweep(CONFIG, ["jcpl"], [0]))
    trainer = programs.Trainer(CONFIG, static_method=method)
    sweep = sweep_lib.for_trainer(CONFIG, ["jcpl"], [0, 1], trainer)
    return Trained(trainer, sweep, driver.run_sweep(trainer, sweep, progress=False).state)


def _evaluate(trained, state=None, trace=True, episodes=2):
    ev = jax.jit(evaluation.make_evaluator(trained.trainer.env, trained.trainer.agent, episodes, 4, trace=trace))
    contexts = jnp.asarray([0.1, 1.0, 5.0])
    state = trained.state if state is None else state
    return ev(state.agent.params, state.method, contexts, evaluation.eval_keys(trained.sweep.seeds), jnp.zeros(2, bool))


def test_shapes_and_first_latent_is_zero(trained):
    out = _evaluate(trained)
    assert out.returns.shape == (2, 3, 2) and out.latents.shape == (2, 3, 2, 2)
    assert out.trace.shape == (2, 3, 2, 200, 2)
    assert np.all(np.asarray(out.trace[..., 0, :]) == 0)  # first step acts on latent 0
    assert np.all(np.abs(np.asarray(out.trace[..., 1, :])) > 0)  # then on the episode's own list
    assert np.all(np.asarray(out.lengths) == 200)
    # the authors' Table 4 protocol: per-step latents of the first episode, the initial 0 included
    assert out.latent_steps.shape == (2, 3, evaluation.STEP_LATENTS, 2)
    np.testing.assert_array_equal(out.latent_steps, out.trace[:, :, 0, :evaluation.STEP_LATENTS])


def test_evaluation_never_reads_the_training_replay(trained):
    poisoned = trained.state.replace(buffer=jax.tree.map(lambda x: jnp.full_like(x, 7) if x.dtype != bool else x,
                                                         trained.state.buffer))
    a, b = _evaluate(trained), _evaluate(trained, poisoned)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_latent_is_the_mean_embedding_of_the_episode_so_far(trained):
    """Re-run one episode by hand: steps 1..h use the mean over all transitions so far."""
    trainer = trained.trainer
    enc = trainer.agent.encoder
    params = jax.tree.map(lambda x: x[0], trained.state.agent.params)
    method = methods.make_method("jcpl", trainer.contexts)
    env = trainer.env
    ev = jax.jit(evaluation.make_evaluator(env, trainer.agent, 1, 4, trace=True))
    out = ev(jax.tree.map(lambda x: x[None], params), methods.stack([method]), jnp.asarray([0.5]),
             evaluation.eval_keys([0]), jnp.zeros(1, bool))
    trace = np.asarray(out.trace[0, 0, 0])  # (T, 2) latent acted on at each step
    # replay the same episode: same keys as the evaluator
    key = jax.random.fold_in(evaluation.eval_keys([0])[0], 0)
    key = jax.random.split(key, 1)[0]
    k_reset, k_steps = jax.random.split(key)
    state = env.reset(k_reset, jnp.float32(0.5))
    embs = []
    for t, k in enumerate(jax.random.split(k_steps, env.episode_length)[:4]):
        k_act, _ = jax.random.split(k)
        np.testing.assert_allclose(trace[t], np.mean(embs, 0) if embs else 0.0, rtol=1e-5, atol=1e-6)
        s = trainer.agent.augment(state.obs, jnp.float32(0.5), jnp.asarray(trace[t]), method)
        action = networks.sample_action(*trainer.agent.actor.apply(params.actor, s), k_act)[0]
        nxt = env.step(state, action, jnp.float32(0.5))
        embs.append(np.asarray(enc.apply(params.encoder, state.obs, action, nxt.obs)))
        state = nxt


def test_random_reference_is_reproducible_and_per_context():
    a = evaluate_runs.evaluate_random("pendulum", [0, 1], 3)
    b = evaluate_runs.evaluate_random("pendulum", [0, 1], 3)
    np.testing.assert_array_equal(np.asarray(a.returns), np.asarray(b.returns))
    assert a.returns.shape == (2, 10, 3)
    assert not np.allclose(a.returns[0], a.returns[1])  # seeds differ


def test_random_reference_rows_of_the_sweeps_evaluation_equal_the_reference_alone(trained):
    """The random reference as a mode of the one compiled evaluator: rows after the sweep's runs
    act uniformly at random and give what the reference evaluated alone gives."""
    trainer, state, sweep = trained.trainer, trained.state, trained.sweep
    runs, rand = evaluate_runs.evaluate_sweep(trainer, state, sweep, 3, random_seeds=[0, 1])
    alone = evaluate_runs.evaluate_random("pendulum", [0, 1], 3)
    np.testing.assert_allclose(rand.returns, np.asarray(alone.returns), rtol=1e-5)
    assert runs.returns.shape == (2, 10, 3)
    np.testing.assert_allclose(runs.returns, evaluate_runs.evaluate_sweep(trainer, state, sweep, 3).returns,
                               rtol=1e-5)


def test_the_runs_grow_in_one_program(trained, monkeypatch):
    """The random reference's rows are the sweep's first run repeated, appended in one compiled
    program: op by op, each leaf's ops are programs of their own, which in a job of several
    processes may run in different orders on different processes and wait on each other forever."""
    from jax._src import dispatch

    params = trained.state.agent.params
    eager, apply = [], dispatch.apply_primitive
    monkeypatch.setattr(dispatch, "apply_primitive", lambda prim, *a, **k: eager.append(prim.name) or apply(prim, *a, **k))
    grown = trained.trainer.runs.grow(params, 3)
    assert eager == []
    for x, y in zip(jax.tree.leaves(params), jax.tree.leaves(grown)):
        np.testing.assert_array_equal(np.asarray(y), np.concatenate([np.asarray(x)] + [np.asarray(x)[:1]] * 3))


def test_scores_carry_an_mjx_bodys_forward_velocity_and_the_ant_mass_mode(tmp_path, trained):
    """scores.npz carries each MJX episode's mean forward velocity (m/s) beside its returns, and the
    Ant's mass mode; the classic envs report no extra measure. (An MJX body's evaluation measures
    the velocity: tests/test_mjx.py's HalfCheetah run through the command line.)"""
    full = evaluation.Evaluation(returns=np.zeros((1, 11, 2)), lengths=np.ones((1, 11, 2)),
                                 latents=np.zeros((1, 11, 2, 2)), trace=None,
                                 info={"forward_velocity": np.full((1, 11, 2), 0.5)}, latent_steps=np.zeros((1, 11, 3, 2)))
    evaluate_runs.write_scores(str(tmp_path), "ant", full, ["hidden"], [0], 2, 100)
    with np.load(tmp_path / "scores.npz") as f:
        assert f["forward_velocity"].shape == (1, 11, 2) and str(f["ant_mass"]) == "relative"
        np.testing.assert_array_equal(f["forward_velocity"], 0.5)
    pendulum = _evaluate(trained)
    assert pendulum.info == {}


def test_the_evaluate_command_runs_the_interventions_into_the_run_folder(tmp_path, capsys):
    import json

    from jcpl_jax import api
    from jcpl_jax import evaluate as evaluate_cli

    out = str(tmp_path / "run")
    api.train_sweep(CONFIG, ["jcpl"], [0, 1], out=out, progress=False)
    assert evaluate_cli.main([out, "--episodes", "2", "--interventions"]) == 0
    scores = np.load(tmp_path / "run" / "scores.npz")
    for condition in evaluation.INTERVENTIONS:
        assert scores[f"returns_{condition}"].shape == scores["returns"].shape == (2, 10, 2)
    measured = json.load(open(tmp_path / "run" / "summary.json"))["interventions"]["jcpl"]
    low, high = measured["own_minus_swapped"][1:]
    assert low <= measured["own_minus_swapped"][0] <= high and measured["seeds"] == 2
    assert (tmp_path / "run" / "figures" / "interventions.png").stat().st_size > 0
    assert "| pendulum | jcpl |" in capsys.readouterr().out
