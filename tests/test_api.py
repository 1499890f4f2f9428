"""The Python API: train a sweep, load a trained policy back, and get the saved scores again."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jcpl_jax
from jcpl_jax import envs
from jcpl_jax.algorithm import evaluation

# test_train.py's TINY: its mixed-method sweep of these methods' 6 runs builds the programs this one loads
CONFIG = jcpl_jax.RunConfig(env="pendulum", steps=500, log_every=100, eval_episodes=2,
                            sac=jcpl_jax.SACConfig(batch_size=16, learning_starts=200, hidden_sizes=(16, 16)),
                            encoder=jcpl_jax.EncoderConfig(context_list_size=4))
METHODS = ["hidden", "jcpl", "predictive"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("api") / "run"
    result = jcpl_jax.train_sweep(CONFIG, methods=METHODS, seeds=[3, 4], out=str(out), progress=False)
    return out, result


def test_train_sweep_returns_and_writes_the_sweep(trained):
    out, result = trained
    assert result.labels == ["hidden", "hidden", "jcpl", "jcpl", "predictive", "predictive"]
    assert result.seeds == [3, 4, 3, 4, 3, 4] and result.evaluation.returns.shape == (6, 10, 2)
    with np.load(out / "scores.npz") as f:
        np.testing.assert_array_equal(f["returns"], result.evaluation.returns)
    assert (out / "status").read_text().startswith("finished")


@pytest.mark.parametrize("method, seed, row", [("jcpl", 4, 3), ("predictive", 3, 4)])
def test_a_loaded_policy_replays_the_saved_scores(trained, method, seed, row):
    out, _ = trained
    policy = jcpl_jax.load_policy(str(out), method=method, seed=seed)
    assert (policy.label, policy.seed) == (method, seed)
    env = envs.make("pendulum")
    with np.load(out / "scores.npz") as f:
        saved, contexts = f["returns"][row], f["contexts"]

    @jax.jit
    def returns(policy):  # every eval context x episode, vmapped: the Policy is a pytree
        def one(i, e):
            key = evaluation.episode_key(policy.eval_key, i, e, 2)
            return policy.episode(env, jnp.asarray(contexts)[i], key).episode_return
        idx, eps = jnp.meshgrid(jnp.arange(len(contexts)), jnp.arange(2), indexing="ij")
        return jax.vmap(jax.vmap(one))(idx, eps)

    np.testing.assert_allclose(np.asarray(returns(policy)), saved, rtol=1e-4, atol=1e-3)


def test_act_takes_a_context_list_or_a_latent(trained):
    out, _ = trained
    policy = jcpl_jax.load_policy(str(out), method="jcpl", seed=3)
    key = jax.random.PRNGKey(0)
    obs = jnp.array([1.0, 0.0, 0.0])
    rows = jax.random.normal(jax.random.PRNGKey(1), (4, 2 * 3 + 1))  # (s, a, s') x h
    latent = policy.latent(rows)
    assert latent.shape == (2,)
    a_list, a_latent = policy.act(obs, rows, key), policy.act(obs, latent, key)
    np.testing.assert_allclose(a_list, a_latent, rtol=1e-6)
    assert a_list.shape == (1,) and -1 <= float(a_list[0]) <= 1
    # batched: a vmap over observations and lists
    batch = jax.vmap(policy.act, (0, 0, None))(jnp.stack([obs, -obs]), jnp.stack([rows, rows * 2]), key)
    assert batch.shape == (2, 1)


def test_load_policy_names_what_the_folder_holds(trained):
    out, _ = trained
    with pytest.raises(ValueError, match="picks 0 runs; it holds hidden seed 3, hidden seed 4, jcpl seed 3"):
        jcpl_jax.load_policy(str(out), method="explicit")


def test_evaluate_sweep_from_a_folder_equals_the_saved_scores(trained):
    out, result = trained
    again = jcpl_jax.evaluate_sweep(str(out), episodes=2)
    np.testing.assert_array_equal(again.returns, result.evaluation.returns)
