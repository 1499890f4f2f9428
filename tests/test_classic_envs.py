"""The pure-JAX classic envs against gymnasium, on identical states and actions.

Each test runs >= 100 random steps per context (auto-resetting when an episode ends). Before
every step the reference env is put into exactly our state, so the two are compared one step at
a time and the comparison cannot drift through chaotic dynamics.
"""

from functools import partial

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jcpl_jax import envs
from jcpl_jax.envs import classic, features

STEPS = 120
RTOL = ATOL = 1e-5  # float32 here, float64 in gymnasium


def _contexts(env):
    cs = env.contexts
    return [cs.train[0], cs.train[-1], cs.eval[0], cs.eval[-1], cs.eval[len(cs.eval) // 2]]


def _run_against(env_name, make_ref, set_ref, ref_step, env=None, contexts=None):
    """`env` (default: `envs.make(env_name)`) against gymnasium's env `make_ref(c)` at each context
    `c` of `contexts` (default: five of the paper's values), one step at a time."""
    env = env or envs.make(env_name)
    step, reset = jax.jit(env.step), jax.jit(env.reset)
    rng = np.random.default_rng(0)
    key = jax.random.PRNGKey(0)
    for c in (_contexts(env) if contexts is None else contexts):
        ref = make_ref(c)
        ctx = jnp.asarray(c, jnp.float32)
        key, k = jax.random.split(key)
        state = reset(k, ctx)
        for _ in range(STEPS):
            a = rng.uniform(-1, 1, size=(env.action_size,)).astype(np.float32)
            set_ref(ref, np.asarray(state.physics, dtype=np.float64))
            obs_ref, r_ref, term_ref = ref_step(ref, a)
            state = step(state, jnp.asarray(a), ctx)
            np.testing.assert_allclose(np.asarray(state.obs), obs_ref, rtol=RTOL, atol=ATOL,
                                       err_msg=f"{env_name} context {c}")
            np.testing.assert_allclose(float(state.reward), r_ref, rtol=RTOL, atol=ATOL)
            assert bool(state.terminated) == term_ref, f"{env_name} context {c}"
            if state.terminated or state.truncated:
                key, k = jax.random.split(key)
                state = reset(k, ctx)


def test_pendulum_matches_gymnasium():
    def make_ref(c):
        ref = gym.make("Pendulum-v1").unwrapped
        ref.reset(seed=0)
        ref.l = float(c)
        return ref

    def set_ref(ref, physics):
        ref.state = physics.copy()

    def ref_step(ref, a):
        obs, r, term, _, _ = ref.step(2.0 * a.astype(np.float64))  # our action a is torque / 2
        return obs, r, term

    _run_against("pendulum", make_ref, set_ref, ref_step)


def test_mountaincar_matches_gymnasium_with_carl_goal():
    def make_ref(c):
        ref = gym.make("MountainCarContinuous-v0").unwrapped
        ref.reset(seed=0)
        ref.power = float(c)
        ref.goal_position = 0.5  # CARL's default; gymnasium's own is 0.45
        return ref

    def set_ref(ref, physics):
        ref.state = physics.astype(np.float32)

    def ref_step(ref, a):
        obs, r, term, _, _ = ref.step(a)
        return obs, r, term

    _run_against("mountaincar", make_ref, set_ref, ref_step)


def test_continuous_cartpole_matches_gymnasium():
    # gymnasium's CartPole is discrete (force = +-force_mag); a continuous force 10a is the same
    # code with force_mag = 10|a| and the action's sign as the discrete choice.
    def make_ref(c):
        ref = gym.make("CartPole-v1").unwrapped
        ref.reset(seed=0)
        ref.tau = float(c)
        return ref

    def set_ref(ref, physics):
        ref.state = physics.copy()
        ref.steps_beyond_terminated = None

    def ref_step(ref, a):
        ref.force_mag = 10.0 * abs(float(a[0]))
        obs, r, term, _, _ = ref.step(int(a[0] > 0))
        return obs, r, term

    _run_against("cartpole", make_ref, set_ref, ref_step)


def _resets(name, n=4000):
    env = envs.make(name)
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    ctx = jnp.full((n,), env.contexts.default, jnp.float32)
    return jax.jit(jax.vmap(env.reset))(keys, ctx)


def test_pendulum_reset_follows_carl():
    """CARL's CustomPendulum.reset: theta ~ U(-pi, pi), theta_dot ~ U(-1, 1) (both signs)."""
    s = _resets("pendulum")
    th, thdot = np.asarray(s.physics).T
    assert th.min() >= -np.pi and th.max() <= np.pi and thdot.min() >= -1 and thdot.max() <= 1
    assert th.min() < -3.0 and th.max() > 3.0 and thdot.min() < -0.98 and thdot.max() > 0.98
    assert abs(np.mean(th < 0) - 0.5) < 0.03 and abs(np.mean(thdot < 0) - 0.5) < 0.03  # not half the states
    assert abs(th.std() - np.pi / np.sqrt(3)) < 0.05 and abs(thdot.std() - 1 / np.sqrt(3)) < 0.02
    np.testing.assert_allclose(np.asarray(s.obs), np.stack([np.cos(th), np.sin(th), thdot], 1), atol=1e-6)


def test_cartpole_reset_follows_carl():
    x = np.asarray(_resets("cartpole").physics)
    assert np.abs(x).max() <= 0.1 and np.abs(x).max() > 0.09  # U(-0.1, 0.1), not gymnasium's 0.05
    assert np.all(np.abs(x.mean(0)) < 0.01)


def test_mountaincar_reset_follows_gymnasium():
    x = np.asarray(_resets("mountaincar").physics)
    assert x[:, 0].min() >= -0.6 and x[:, 0].max() <= -0.4 and np.all(x[:, 1] == 0)


def test_episode_lengths_and_dimensions():
    dims = {name: (envs.make(name).observation_size, envs.make(name).action_size,
                   envs.make(name).episode_length) for name in ("cartpole", "pendulum", "mountaincar")}
    assert dims == {"cartpole": (4, 1, 200), "pendulum": (3, 1, 200), "mountaincar": (2, 1, 999)}


def test_auto_reset_keeps_final_observation_and_bookkeeping():
    env = envs.make("pendulum")
    ctx = jnp.float32(1.0)
    a = jnp.array([0.3])
    step = jax.jit(lambda s, k: envs.step_auto_reset(env, s, a, ctx, k))
    state = env.reset(jax.random.PRNGKey(0), ctx)
    total = 0.0
    for t in range(env.episode_length):
        before = state
        state, reached = step(state, jax.random.PRNGKey(t + 1))
        total += float(reached.reward)
    # the last step truncated the episode: `reached` holds s', `state` a fresh episode
    assert bool(reached.truncated) and not bool(reached.terminated)
    assert int(reached.time) == env.episode_length
    np.testing.assert_allclose(float(reached.episode_return), total, rtol=1e-5)
    np.testing.assert_allclose(reached.obs, env.step(before, a, ctx).obs, rtol=1e-6)
    assert int(state.time) == 0 and float(state.episode_return) == 0.0
    assert not np.allclose(state.obs, reached.obs)


def test_auto_reset_restarts_from_reset_for_step_where_an_env_has_one():
    """An env's cheaper `reset_for_step` (Ant's) is what the auto-reset starts new episodes from."""
    base = envs.make("cartpole")

    class Marked:  # cartpole whose auto-reset state is told apart by its return
        def __getattr__(self, name):
            return getattr(base, name)

        def reset_for_step(self, key, context):
            return base.reset(key, context).replace(episode_return=jnp.float32(-7.0))

    ctx, key = jnp.float32(0.2), jax.random.PRNGKey(1)
    state = base.reset(jax.random.PRNGKey(0), ctx).replace(time=jnp.int32(base.episode_length - 1))
    follow, reached = envs.step_auto_reset(Marked(), state, jnp.array([1.0]), ctx, key)
    assert bool(reached.done) and float(follow.episode_return) == -7.0
    np.testing.assert_array_equal(follow.obs, base.reset(key, ctx).obs)


def test_auto_reset_on_termination():
    env = envs.make("cartpole")
    ctx = jnp.float32(0.2)  # a coarse step: the pole falls within a few steps
    state = env.reset(jax.random.PRNGKey(0), ctx)
    step = jax.jit(lambda s, k: envs.step_auto_reset(env, s, jnp.array([1.0]), ctx, k))
    for t in range(50):
        state, reached = step(state, jax.random.PRNGKey(t))
        if reached.terminated:
            break
    assert bool(reached.terminated) and not bool(reached.truncated)
    assert float(reached.episode_return) == int(reached.time)  # reward 1 per step, the last too
    assert int(state.time) == 0


@pytest.mark.parametrize("name", ["cartpole", "pendulum", "mountaincar"])
def test_finite_and_within_reward_range_for_every_eval_context(name):
    env = envs.make(name)
    n = 64
    ctx = jnp.resize(jnp.asarray(env.contexts.eval, jnp.float32), (n,))  # every C_eval value
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    state = jax.vmap(env.reset)(keys, ctx)

    @jax.jit
    def rollout(state, key):
        def body(state, key):
            ka, kr = jax.random.split(key)
            a = jax.random.uniform(ka, (n, env.action_size), minval=-1, maxval=1)
            state, reached = jax.vmap(partial(envs.step_auto_reset, env))(
                state, a, ctx, jax.random.split(kr, n))
            return state, (reached.obs, reached.reward)
        return jax.lax.scan(body, state, jax.random.split(key, 300))

    _, (obs, rew) = rollout(state, jax.random.PRNGKey(1))
    assert np.isfinite(np.asarray(obs)).all() and np.isfinite(np.asarray(rew)).all()
    # the per-step bounds the divergence flags build on (`jcpl_jax.divergence`)
    r_min, r_max = env.reward_range
    assert r_min - 1e-4 <= float(np.min(rew)) and float(np.max(rew)) <= r_max + 1e-4, (np.min(rew), np.max(rew))


# Every CARL feature of the classic envs (`envs.features`) against gymnasium with that attribute
# changed. CARL sets a feature as an attribute of gymnasium's env; where gymnasium derives a
# quantity from it in its constructor (CartPole's total mass and mass x length), the oracle derives
# it again, as the physics has it. The reset features are checked on their distributions below.
DYNAMICS = {
    "pendulum": {"max_speed": 5.0, "dt": 0.03, "g": 4.0, "m": 2.0, "l": 0.6},
    "cartpole": {"gravity": 15.0, "masscart": 2.5, "masspole": 0.5, "length": 1.2, "force_mag": 25.0,
                 "tau": 0.01},
    "mountaincar": {"min_position": -1.0, "max_position": 0.8, "max_speed": 0.05, "goal_position": 0.3,
                    "goal_velocity": 0.01, "power": 0.004},
}


def _oracle(env_name, values):
    """gymnasium's env with CARL's defaults overridden by `values`, and its set_ref and ref_step."""
    full = {**features.defaults(env_name), **values}
    if env_name == "pendulum":
        ref = gym.make("Pendulum-v1").unwrapped
        for k in ("max_speed", "dt", "g", "m", "l"):
            setattr(ref, k, full[k])
        return ref, lambda ref, s: setattr(ref, "state", s.copy()), \
            lambda ref, a: ref.step(2.0 * a.astype(np.float64))[:3]
    if env_name == "mountaincar":
        ref = gym.make("MountainCarContinuous-v0").unwrapped
        for k in ("min_position", "max_position", "max_speed", "goal_position", "goal_velocity", "power"):
            setattr(ref, k, full[k])
        return ref, lambda ref, s: setattr(ref, "state", s.astype(np.float32)), lambda ref, a: ref.step(a)[:3]
    ref = gym.make("CartPole-v1").unwrapped
    for k in ("gravity", "masscart", "masspole", "length", "tau"):
        setattr(ref, k, full[k])
    ref.total_mass, ref.polemass_length = full["masspole"] + full["masscart"], full["masspole"] * full["length"]

    def set_ref(ref, s):
        ref.state, ref.steps_beyond_terminated = s.copy(), None

    def ref_step(ref, a):  # the continuous force F a as gymnasium's discrete push of |F a|
        ref.force_mag = full["force_mag"] * abs(float(a[0]))
        return ref.step(int(a[0] > 0))[:3]

    return ref, set_ref, ref_step


@pytest.mark.parametrize("env_name, feature", [(e, f) for e, fs in DYNAMICS.items() for f in fs])
def test_each_carl_feature_matches_gymnasium_with_that_parameter(env_name, feature):
    env = type(envs.make(env_name))(context_features=(feature,))
    value = DYNAMICS[env_name][feature]
    ref, set_ref, ref_step = _oracle(env_name, {feature: value})
    ref.reset(seed=0)
    _run_against(env_name, lambda c: ref, set_ref, ref_step, env=env, contexts=[value])


@pytest.mark.parametrize("env_name", list(DYNAMICS))
def test_one_vmapped_step_steps_instances_that_differ_in_every_feature(env_name):
    """All dynamics features at once: four instances, each feature at its default or changed in
    turn, stepped by one vmapped call from random states and compared with gymnasium one by one."""
    names = tuple(DYNAMICS[env_name])
    env = type(envs.make(env_name))(context_features=names)
    defaults = features.defaults(env_name)
    rng = np.random.default_rng(1)
    rows = [{n: (DYNAMICS[env_name][n] if (i + j) % 2 else defaults[n]) for j, n in enumerate(names)}
            for i in range(4)]
    ctx = jnp.asarray(np.stack([features.vector(env_name, names, r) for r in rows]))
    assert ctx.shape == (4, len(names))
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 4), ctx)
    step = jax.jit(jax.vmap(env.step))
    for _ in range(40):
        a = rng.uniform(-1, 1, size=(4, 1)).astype(np.float32)
        physics = np.asarray(state.physics, np.float64)
        state = step(state, jnp.asarray(a), ctx)
        for i, row in enumerate(rows):
            ref, set_ref, ref_step = _oracle(env_name, row)
            ref.reset(seed=0)
            set_ref(ref, physics[i])
            obs, r, term = ref_step(ref, a[i])
            np.testing.assert_allclose(np.asarray(state.obs[i]), obs, rtol=RTOL, atol=ATOL, err_msg=str(row))
            np.testing.assert_allclose(float(state.reward[i]), r, rtol=RTOL, atol=ATOL)
            assert bool(state.terminated[i]) == term, row


def test_the_reset_features_set_the_reset_distributions():
    n, key = 4000, jax.random.PRNGKey(2)
    pend = classic.Pendulum(context_features=("initial_angle_max", "initial_velocity_max"))
    s = jax.vmap(pend.reset)(jax.random.split(key, n), jnp.tile(jnp.float32([0.5, 3.0]), (n, 1)))
    th, thdot = np.asarray(s.physics).T
    assert np.abs(th).max() <= 0.5 and np.abs(th).max() > 0.49 and np.abs(thdot).max() <= 3 and thdot.max() > 2.95
    car = classic.MountainCar(context_features=("min_position_start", "max_position_start",
                                                      "min_velocity_start", "max_velocity_start"))
    s = jax.vmap(car.reset)(jax.random.split(key, n), jnp.tile(jnp.float32([-1.0, -0.9, -0.02, 0.01]), (n, 1)))
    x, v = np.asarray(s.physics).T
    assert x.min() >= -1.0 and x.max() <= -0.9 and x.max() - x.min() > 0.09
    assert v.min() >= -0.02 and v.max() <= 0.01 and v.max() - v.min() > 0.025
    # the paper's MountainCar (power only) draws the position it always drew: velocity features off
    paper, power = envs.make("mountaincar"), classic.MountainCar(context_features=("power", "max_speed"))
    np.testing.assert_array_equal(paper.reset(key, jnp.float32(1.0)).physics,
                                  power.reset(key, jnp.float32([1.0, 0.07])).physics)


def test_feature_names_and_values_are_checked_by_name():
    with pytest.raises(ValueError, match="pendulum has no context feature 'mass'; its features: max_speed, dt, g"):
        classic.Pendulum(context_features=("g", "mass"))
    with pytest.raises(ValueError, match="named twice"):
        classic.CartPole(context_features=("tau", "tau"))
    with pytest.raises(ValueError, match=r"'masspole' \(pole mass\) must be finite and lie in \[0.01, 1.0\], got 2.0"):
        features.vector("cartpole", ("masspole",), {"masspole": 2.0})
    np.testing.assert_array_equal(features.vector("cartpole", ("length", "tau"), {"tau": 0.05}), np.float32([0.5, 0.05]))
    assert [f.name for f in features.of("cartpole")] == ["gravity", "masscart", "masspole", "length", "force_mag",
                                                         "tau"]
