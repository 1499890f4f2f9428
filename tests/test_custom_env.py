"""Your own env: a toy contextual env defined here, registered with `envs.register`, trained,
evaluated and reported on through the API and the command lines like a paper env."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jcpl_jax
from jcpl_jax import envs, evaluate, reproduce, train
from jcpl_jax.contexts import ContextSet
from jcpl_jax.envs.base import initial_state, next_state

DRIFT = ContextSet(env="drift", feature="push", description="a constant push on the point", unit="m/s", default=0.0,
                   train=(-0.5, 0.0, 0.5), eval=(-1.0, -0.25, 0.25, 1.0))


@dataclasses.dataclass(frozen=True)
class Drift:
    """A point on a line pushed by the context at every step; the agent steers it back to 0.
    x' = x + dt (a + c), reward -x^2, 40 steps an episode, x_0 ~ U(-1, 1)."""

    name: str = "drift"
    observation_size: int = 1
    action_size: int = 1
    action_scale: float = 1.0
    reward_range: tuple = (-25.0, 0.0)  # |x| stays below 5 within an episode
    episode_length: int = 40
    contexts: ContextSet = DRIFT
    dt: float = 0.1

    def reset(self, key, context):
        x = jax.random.uniform(key, (1,), jnp.float32, -1.0, 1.0)
        return initial_state(x, x)

    def step(self, state, action, context):
        x = state.physics + self.dt * (jnp.clip(action, -1, 1) + context)
        return next_state(state, x, x, -jnp.sum(x**2), False, self.episode_length)


@pytest.fixture(scope="module", autouse=True)
def drift():
    envs.register("drift", Drift, DRIFT, replace=True)
    yield
    envs.REGISTRY.pop("drift", None)


TINY = ["--steps", "600", "--learning-starts", "200", "--batch-size", "16", "--hidden-sizes", "16", "16",
        "--log-every", "200", "--context-list-size", "4"]


def test_register_refuses_a_taken_name_a_bad_name_and_context_sets_that_are_not_its_own():
    with pytest.raises(ValueError, match="'pendulum' exists already \\(a built-in env\\)"):
        envs.register("pendulum", Drift, dataclasses.replace(DRIFT, env="pendulum"))
    with pytest.raises(ValueError, match="pass replace=True"):
        envs.register("drift", Drift, DRIFT)
    with pytest.raises(ValueError, match="a folder name"):
        envs.register("my env/1", Drift, DRIFT)
    with pytest.raises(ValueError, match="not the name it is registered under"):
        envs.register("drift2", Drift, DRIFT)
    with pytest.raises(ValueError, match="C_eval"):
        envs.register("drift3", Drift, dataclasses.replace(DRIFT, env="drift3", eval=()))
    assert "drift2" not in envs.REGISTRY and "drift3" not in envs.REGISTRY
    envs.register("drift4", lambda: Drift(), dataclasses.replace(DRIFT, env="drift4"))
    try:
        with pytest.raises(ValueError, match="other context sets than were registered"):
            envs.make("drift4")  # its factory builds an env with DRIFT's sets, not drift4's
    finally:
        envs.REGISTRY.pop("drift4")


def test_the_api_trains_and_evaluates_a_registered_env(tmp_path):
    # TINY's config, as the command line's below: their programs are compiled once
    config = jcpl_jax.RunConfig(env="drift", method="jcpl", steps=600, eval_episodes=1,
                                sac=jcpl_jax.SACConfig(learning_starts=200, batch_size=16, hidden_sizes=(16, 16)),
                                encoder=jcpl_jax.EncoderConfig(context_list_size=4), log_every=200)
    result = jcpl_jax.train_sweep(config, methods=["jcpl"], seeds=[0], out=str(tmp_path / "api"))
    returns = np.asarray(result.evaluation.returns)
    assert returns.shape == (1, len(DRIFT.eval), 1) and np.all(np.isfinite(returns)) and np.all(returns <= 0)
    policy = jcpl_jax.load_policy(str(tmp_path / "api"), method="jcpl", seed=0)
    episode = policy.episode(Drift(), 0.25, jax.random.PRNGKey(0))
    assert int(episode.length) == 40


def test_the_command_lines_train_evaluate_and_report_a_registered_env(tmp_path, capsys):
    run = tmp_path / "run"
    assert train.main(["--env", "drift", "--method", "jcpl", "--seeds", "1", "--eval-episodes", "1",
                       "--no-tensorboard", "--out", str(run)] + TINY) == 0
    assert "zero-shot return on C_eval (drift: 2 interpolation + 2 extrapolation contexts" in capsys.readouterr().out
    assert evaluate.main([str(run), "--episodes", "1"]) == 0
    assert json.loads((run / "config.json").read_text())["resolved"]["eval_contexts"] == list(DRIFT.eval)
    grid = tmp_path / "grid"
    assert reproduce.main(["--envs", "drift", "--methods", "jcpl", "default", "--seeds", "1",
                           "--episodes", "1", "--bootstrap-reps", "50", "--no-interventions", "--out", str(grid)]
                          + TINY) == 0
    summary = json.loads((grid / "drift" / "summary.json").read_text())
    assert summary["env"] == "drift" and set(summary["iqm_raw"]) == {"jcpl", "default"}
    assert (grid / "drift" / "figures" / "violins.png").is_file() and "| drift |" in (grid / "summary.md").read_text()
