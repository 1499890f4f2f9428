"""Brax/MJX Ant: the torso-mass context reaches each vmapped instance's physics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jcpl_jax import envs

STEPS = 20


@pytest.fixture(scope="module")
def ant():
    return envs.make("ant")


def _rollout(env, masses, key=0):
    """Same reset key and the same actions for every instance; only the context differs."""
    n = masses.shape[0]
    keys = jnp.broadcast_to(jax.random.PRNGKey(key), (n, 2))
    actions = jax.random.uniform(jax.random.PRNGKey(1), (STEPS, env.action_size), minval=-1, maxval=1)

    @jax.jit
    def run(keys, masses):
        state = jax.vmap(env.reset)(keys, masses)

        def body(state, a):
            state = jax.vmap(env.step, (0, None, 0))(state, a, masses)
            return state, state.obs
        return jax.lax.scan(body, state, actions)[1]  # (STEPS, n, 27)

    return np.asarray(run(keys, masses))


def test_dimensions(ant):
    assert (ant.observation_size, ant.action_size, ant.episode_length) == (27, 8, 1000)
    assert 0.4 < ant.model_torso_mass < 0.6  # the MJX model's own torso, far below every context


def test_each_vmapped_instance_carries_its_own_torso_mass(ant):
    masses = jnp.asarray(ant.contexts.eval, jnp.float32)
    body_mass = jax.jit(jax.vmap(ant.model))(masses).body_mass  # (11, nbody)
    np.testing.assert_array_equal(body_mass[:, ant.torso_index], masses)
    others = np.delete(np.asarray(body_mass), ant.torso_index, axis=1)
    assert np.all(others == others[0])  # only the torso changes


def test_heavier_torso_changes_the_dynamics(ant):
    obs = _rollout(ant, jnp.array([1.0, 100.0, 100.0]))
    assert np.abs(obs[:, 0] - obs[:, 1]).max() > 0.1  # 1 kg vs 100 kg: different trajectories
    np.testing.assert_array_equal(obs[:, 1], obs[:, 2])  # same mass: identical trajectories
    assert obs[-1, 1, 0] < obs[-1, 0, 0]  # the 100 kg torso sits lower (obs[0] is torso height)


def test_control_env_ignores_the_context():
    obs = _rollout(envs.make("ant-ignore-context"), jnp.array([1.0, 100.0]))
    np.testing.assert_array_equal(obs[:, 0], obs[:, 1])


def test_finite_for_every_eval_context_under_vmap(ant):
    n = 64
    masses = jnp.resize(jnp.asarray(ant.contexts.eval, jnp.float32), (n,))
    keys = jax.random.split(jax.random.PRNGKey(3), n)

    @jax.jit
    def run(keys, masses):
        state = jax.vmap(ant.reset)(keys, masses)

        def body(state, key):
            ka, kr = jax.random.split(key)
            a = jax.random.uniform(ka, (n, ant.action_size), minval=-1, maxval=1)
            state, reached = jax.vmap(lambda s, a, c, k: envs.step_auto_reset(ant, s, a, c, k))(
                state, a, masses, jax.random.split(kr, n))
            return state, (reached.obs, reached.reward)
        return jax.lax.scan(body, state, jax.random.split(jax.random.PRNGKey(4), 10))[1]

    obs, rew = run(keys, masses)
    assert np.isfinite(np.asarray(obs)).all() and np.isfinite(np.asarray(rew)).all()
