"""Varying another CARL feature than the paper's (`--context-features`), or several at once: their
context sets by the rule of `envs.features` or as given, and the whole pipeline (train, evaluate, the
figures, render) on them."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jcpl_jax import contexts, envs, evaluate, train
from jcpl_jax.config import RunConfig
from jcpl_jax.envs import features

TINY = ["--env", "pendulum", "--steps", "600", "--learning-starts", "200", "--hidden-sizes", "16", "16",
        "--batch-size", "16", "--log-every", "100", "--eval-episodes", "1", "--no-tensorboard"]


def test_the_rule_gives_multiples_of_the_default_around_it_and_the_paper_feature_keeps_its_sets():
    g = features.context_set("pendulum", "g")
    assert g.train == (3.536, 7.071, 14.14, 28.28) and g.eval == (1.25, 2.5, 5.0, 10.0, 20.0, 40.0, 80.0)
    assert g.default == 10.0 and not set(g.train) & set(g.eval)
    assert contexts.interpolation_mask(g.eval, g.train).tolist() == [False, False, True, True, True, False, False]
    assert g.label == "g: gravitational acceleration (m/s^2)"
    assert features.context_set("pendulum", "l") is contexts.CONTEXT_SETS["pendulum"]
    # bounds: CartPole's pole mass stops at 1 kg, so the rule's values stay below it
    assert max(features.context_set("cartpole", "masspole").eval) == 0.8
    given = features.context_set("pendulum", "l", eval=(0.5, 2.0))
    assert given.eval == (0.5, 2.0) and given.train == contexts.CONTEXT_SETS["pendulum"].train
    with pytest.raises(ValueError, match="defaults to 0.*give both --train-contexts and --eval-contexts"):
        features.context_set("ant", "viscosity")
    assert features.context_set("ant", "viscosity", train=(0.5, 1.0), eval=(0.0, 2.0)).eval == (0.0, 2.0)


def test_a_config_builds_the_env_that_varies_its_feature():
    config = RunConfig(env="pendulum", context_features=("g",))
    env = envs.from_config(config)
    assert env.contexts == features.context_set("pendulum", "g") and env.context_features == ("g",)
    state = env.reset(jax.random.PRNGKey(0), jnp.float32(10.0))
    low, high = (env.step(state, jnp.zeros(1), jnp.float32(g)).obs for g in (1.25, 80.0))
    assert not np.allclose(low, high)  # the context is the gravity now, not the length
    assert envs.from_config(RunConfig(env="pendulum")) == envs.make("pendulum")  # the paper's env untouched


@pytest.mark.parametrize("args, message", [
    (["--context-features", "gg"], "pendulum has no context feature 'gg'"),
    (["--context-features", "g", "l", "--train-contexts", "5", "0.5", "20"], "lists 3 values for 2 features (g, l)"),
    (["--context-features", "g,l", "--eval-contexts", "5", "0.5", "20", "0"], "'l' (pole length) must be finite and lie"),
    (["--context-features", "g", "--train-contexts", "5", "-3"], "'g' (gravitational acceleration) must be finite"),
])
def test_a_bad_feature_or_value_is_one_line(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as exit_:
        train.main(TINY + args + ["--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run").exists()


def test_the_grid_and_evaluate_vary_the_feature_and_draw_it(tmp_path, capsys):
    """The paper's grid on g (every method's runs and both references on g's C_eval, the figures),
    then `evaluate --interventions` on its runs; a grid with an env that has no g is refused."""
    from jcpl_jax import reproduce

    args = ["--methods", "jcpl", "default", "--seeds", "1", "--steps", "600", "--learning-starts", "200",
            "--episodes", "1", "--hidden-sizes", "16", "16", "--batch-size", "16", "--log-every", "100",
            "--bootstrap-reps", "50", "--workers", "0", "--context-features", "g", "--no-interventions"]
    assert reproduce.main(["--envs", "pendulum", "--out", str(tmp_path / "grid")] + args) == 0  # evaluate adds them
    env = tmp_path / "grid" / "pendulum"
    g = features.context_set("pendulum", "g")
    np.testing.assert_allclose(json.load(open(env / "summary.json"))["contexts"], g.eval)
    for scores in (env / "train" / "scores.npz", env / "references" / "random.npz", env / "references" / "default.npz"):
        with np.load(scores) as f:
            np.testing.assert_allclose(f["contexts"], g.eval)
            assert str(f["feature"]) == "g"
    written = json.load(open(env / "train" / "config.json"))
    assert written["config"]["context_features"] == ["g"] and written["resolved"]["context_feature"] == "g"
    assert written["resolved"]["eval_contexts"] == list(g.eval) and written["resolved"]["default_context"] == 10.0
    assert (env / "figures" / "violins.png").stat().st_size > 0
    capsys.readouterr()
    assert evaluate.main([str(env / "train"), "--episodes", "1", "--interventions"]) == 0
    assert "pendulum: 3 interpolation + 4 extrapolation contexts" in capsys.readouterr().out
    with np.load(env / "train" / "scores.npz") as f:
        assert f["returns_own"].shape == f["returns"].shape == (2, 7, 1)
    assert (env / "train" / "figures" / "interventions.png").stat().st_size > 0
    with pytest.raises(SystemExit) as exit_:
        reproduce.main(["--envs", "pendulum", "cartpole", "--out", str(tmp_path / "two")] + args)
    assert exit_.value.code == 2 and not (tmp_path / "two").exists()


def test_several_features_make_the_grid_of_their_sets_whose_box_is_the_interpolation_region():
    cs = features.context_grid("pendulum", ("g", "l"))
    g, l = features.context_set("pendulum", "g"), contexts.CONTEXT_SETS["pendulum"]
    assert cs.feature == "g,l" and cs.features == ("g", "l") and cs.dim == 2 and cs.default == (10.0, 1.0)
    assert len(cs.train) == 4 * 5 and len(cs.eval) == 7 * 10  # the grids, the first feature slowest
    assert cs.train[:2] == ((g.train[0], l.train[0]), (g.train[0], l.train[1])) and cs.eval[-1] == (80.0, 10.0)
    inside = contexts.interpolation_mask(cs.eval, cs.train)
    g_in, l_in = (contexts.interpolation_mask(s.eval, s.train) for s in (g, l))
    assert inside.tolist() == [a and b for a in g_in for b in l_in] and inside.sum() == 3 * 4
    assert envs.contexts_for(RunConfig(env="pendulum", context_features=("g,l",))) == cs
    assert envs.contexts_for(RunConfig(env="pendulum", context_features=("g", "l"))) == cs
    given = features.context_grid("pendulum", ("g", "l"), train=(5, 0.5, 20, 1.5), eval=(10, 1, 40, 4))
    assert given.train == ((5.0, 0.5), (20.0, 1.5)) and given.eval == ((10.0, 1.0), (40.0, 4.0))
    assert contexts.interpolation_mask(given.eval, given.train).tolist() == [True, False]
    with pytest.raises(ValueError, match="'g' .* got -1"):
        features.context_grid("pendulum", ("g", "l"), eval=(-1, 1))
    assert contexts.format_context(cs.eval[0]) == "(1.25, 0.01)" and contexts.format_context(0.5) == "0.5"


def test_explicit_sees_the_context_vector_scaled_per_feature_and_default_trains_at_the_default_vector():
    from jcpl_jax.algorithm import agent as agent_lib
    from jcpl_jax.algorithm import methods

    config = RunConfig(env="pendulum", context_features=("g", "l"))
    env = envs.from_config(config)
    agent = agent_lib.AgentDef.for_env(env, config.sac, config.encoder)
    assert agent.context_size == 2 and agent.input_size == env.observation_size + 2 + 2
    obs, c, latent = jnp.ones((3, env.observation_size)), jnp.asarray([[5.0, 0.5]] * 3), jnp.full((3, 2), 7.0)
    normalised = methods.make_method("explicit", env.contexts, explicit_context="normalised")
    for method in (normalised, methods.specialise(normalised)):
        x = agent.augment(obs, c, latent, method)
        np.testing.assert_allclose(x[:, env.observation_size:], [[0.5, 0.5, 0.0, 0.0]] * 3)  # c / (10, 1); no latent
    raw = agent.augment(obs, c, latent, methods.make_method("explicit", env.contexts))
    np.testing.assert_allclose(raw[:, env.observation_size:], [[5.0, 0.5, 0.0, 0.0]] * 3)
    assert agent.input_mask(methods.make_method("hidden", env.contexts)).tolist()[-4:] == [0, 0, 0, 0]
    np.testing.assert_array_equal(methods.train_contexts("default", env.contexts), [[10.0, 1.0]] * 20)
    np.testing.assert_array_equal(methods.train_contexts("jcpl", env.contexts), np.asarray(env.contexts.train, np.float32))
    # one vmapped step over instances that differ in both features: each as the env at that context alone
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 3), jnp.asarray(env.contexts.train[:3]))
    stepped = jax.vmap(env.step)(state, jnp.ones((3, 1)), jnp.asarray(env.contexts.train[:3]))
    for i, (gi, li) in enumerate(env.contexts.train[:3]):
        alone = dataclasses.replace(env.__class__(), context_features=("g", "l"), contexts=env.contexts)
        one = alone.step(jax.tree.map(lambda x: x[i], state), jnp.ones(1), jnp.asarray([gi, li], jnp.float32))
        np.testing.assert_allclose(stepped.obs[i], one.obs, rtol=1e-6)


def test_two_features_run_the_grid_evaluate_and_render_to_a_heatmap(tmp_path, capsys):
    """`reproduce --context-features g l` on given 2 x 2 / 3 x 3 grids: every file holds the context
    vectors, the report draws return and own - swapped over the grid, `evaluate` and `render` take
    the run; render refuses a context of the wrong size."""
    from jcpl_jax import render, reproduce

    train_grid = [5, 0.5, 5, 1.5, 20, 0.5, 20, 1.5]
    eval_grid = [v for g in (2.5, 10, 40) for l in (0.25, 1.0, 4.0) for v in (g, l)]
    args = ["--envs", "pendulum", "--methods", "jcpl", "default", "--seeds", "1", "--steps", "800",
            "--learning-starts", "200", "--episodes", "1", "--hidden-sizes", "16", "16", "--batch-size", "16",
            "--log-every", "100", "--bootstrap-reps", "50", "--workers", "0", "--context-features", "g", "l",
            "--train-contexts", *map(str, train_grid), "--eval-contexts", *map(str, eval_grid)]
    assert reproduce.main(args + ["--out", str(tmp_path / "grid")]) == 0
    env = tmp_path / "grid" / "pendulum"
    expected = np.asarray(eval_grid, np.float32).reshape(9, 2)
    for scores in (env / "train" / "scores.npz", env / "references" / "random.npz", env / "references" / "default.npz"):
        with np.load(scores) as f:
            np.testing.assert_allclose(f["contexts"], expected)
            assert str(f["feature"]) == "g,l"
    with np.load(env / "train" / "scores.npz") as f:
        assert f["interpolation"].tolist() == [i == 4 for i in range(9)]  # (10, 1) alone inside the box
        assert f["returns"].shape == f["returns_swapped"].shape == (2, 9, 1)
        np.testing.assert_allclose(f["train_contexts"], np.asarray(train_grid, np.float32).reshape(4, 2))
    summary = json.load(open(env / "summary.json"))
    np.testing.assert_allclose(summary["contexts"], expected)
    for figure in ("heatmap", "heatmap_interventions", "violins", "latents"):
        assert (env / "figures" / f"{figure}.png").stat().st_size > 0, figure
    assert "| pendulum | jcpl |" in (env / "tables.md").read_text()
    capsys.readouterr()
    assert evaluate.main([str(env / "train"), "--episodes", "1"]) == 0
    assert "pendulum: 1 interpolation + 8 extrapolation contexts" in capsys.readouterr().out
    out = tmp_path / "clip.png"
    assert render.main([str(env / "train"), "--method", "jcpl", "--context", "10", "1", "--frames", "4",
                        "--out", str(out)]) == 0
    assert out.stat().st_size > 0 and "g,l = (10, 1)" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        render.main([str(env / "train"), "--method", "jcpl", "--context", "10", "--out", str(tmp_path / "x.png")])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "takes 2 value(s) per context" in err and len(err.strip().splitlines()) == 1


@pytest.mark.traces
def test_a_context_vector_is_data_other_values_run_in_the_same_programs():
    """Two sweeps of one 2-feature config whose training context vectors differ: the second runs in
    the first's programs (each traced once) and its runs see the other physics."""
    from jcpl_jax.config import EncoderConfig, SACConfig
    from jcpl_jax.running import driver, programs
    from jcpl_jax.running import sweep as sweep_lib

    config = RunConfig(env="pendulum", method="jcpl", steps=300, log_every=100, context_features=("g", "l"),
                       train_contexts=(5.0, 0.5, 20.0, 1.5), eval_contexts=(10.0, 1.0, 40.0, 4.0),
                       sac=SACConfig(batch_size=16, learning_starts=100, hidden_sizes=(16, 16)),
                       encoder=EncoderConfig(context_list_size=4))
    trainer = programs.Trainer(config)
    sweep = sweep_lib.for_trainer(config, ["jcpl"], [0], trainer)
    first = driver.run_sweep(trainer, sweep, progress=False)
    assert sweep.train_contexts.shape == (1, 2, 2)
    other = dataclasses.replace(sweep, train_contexts=np.asarray([[[2.0, 0.3], [30.0, 2.5]]], np.float32))
    second = driver.run_sweep(trainer, other, progress=False)
    assert trainer.traces == {"warmup": 1, "learn_chunk": 1, "learn_iteration": 1, "env_step": 1}
    np.testing.assert_array_equal(np.asarray(second.state.contexts)[0], other.train_contexts[0])
    assert not np.allclose(first.metrics.update.critic_loss, second.metrics.update.critic_loss)
