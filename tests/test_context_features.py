"""Varying another CARL feature than the paper's (`--context-features`): its context sets by the rule
of `envs.features` or as given, and the whole pipeline (train, evaluate, the figures) on it."""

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
    (["--context-features", "g", "l"], "several features at once are not supported yet"),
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
            "--bootstrap-reps", "50", "--workers", "0", "--context-features", "g"]
    assert reproduce.main(["--envs", "pendulum", "--out", str(tmp_path / "grid")] + args) == 0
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
