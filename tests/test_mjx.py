"""Brax's bodies on MJX (the Ant; HalfCheetah, Hopper, Walker2d): the torso-mass context reaches
each vmapped instance's physics, the relative mass mode keeps the model's derived constants
exactly as MuJoCo's C library recomputes them, and CARL's other features (gravity, friction,
viscosity, the other bodies' masses) act as they do in the C library."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jcpl_jax import envs


@pytest.fixture(scope="module")
def ant():
    return envs.make("ant")


def test_dimensions(ant):
    assert (ant.observation_size, ant.action_size, ant.episode_length) == (27, 8, 1000)
    assert 0.4 < ant.model_torso_mass < 0.6  # the MJX model's own torso, far below every context
    # the size is computed from the model, not traced: brax's reset (traced) and ours must agree
    brax_obs = jax.eval_shape(ant._brax.reset, jax.random.PRNGKey(0)).obs
    ours = jax.eval_shape(ant.reset, jax.random.PRNGKey(0), jnp.float32(10.0)).obs
    assert brax_obs.shape == ours.shape == (ant.observation_size,)


@pytest.mark.parametrize("mode", ["relative", "absolute"])
def test_each_vmapped_instance_carries_its_own_torso_mass(mode):
    ant = envs.make("ant", ant_mass=mode)
    masses = jnp.asarray(ant.contexts.eval, jnp.float32)
    body_mass = jax.jit(jax.vmap(ant.model))(masses).body_mass  # (11, nbody)
    expected = masses / 10 * ant.model_torso_mass if mode == "relative" else masses  # CARL's default is 10
    np.testing.assert_allclose(body_mass[:, ant.torso_index], expected, rtol=1e-6)
    others = np.delete(np.asarray(body_mass), ant.torso_index, axis=1)
    assert np.all(others == others[0])  # only the torso changes


MASS_FIELDS = ("body_mass", "body_inertia", "body_subtreemass", "body_invweight0", "dof_invweight0", "dof_M0",
               "actuator_acc0")


@pytest.mark.parametrize("mass", [1.0, 10.0, 100.0])
def test_relative_mass_model_equals_mujoco_set_const(ant, mass):
    """Every field mj_setConst derives from the masses, for the torso and its inertia scaled by c/10
    (the C library, float64, is the oracle; ours is float32)."""
    from jcpl_jax.envs.mjx import scaled_mj_model

    ours = jax.jit(ant.model)(jnp.float32(mass))
    oracle = scaled_mj_model(ant._brax.sys.mj_model, ant.torso_index, mass / 10)
    for field in MASS_FIELDS:
        np.testing.assert_allclose(np.asarray(getattr(ours, field)), getattr(oracle, field), rtol=2e-6, atol=1e-9,
                                   err_msg=field)
    if mass != 10.0:  # the fields do change with the mass (body_invweight0 by 10-80%)
        base = ant._brax.sys
        assert not np.allclose(np.asarray(ours.body_invweight0), np.asarray(base.body_invweight0), rtol=0.05)


def test_absolute_mass_sets_the_torso_alone():
    ant = envs.make("ant", ant_mass="absolute")
    ours, base = jax.jit(ant.model)(jnp.float32(55.0)), ant._brax.sys
    assert float(ours.body_mass[ant.torso_index]) == 55.0
    for field in MASS_FIELDS[1:]:
        np.testing.assert_array_equal(np.asarray(getattr(ours, field)), np.asarray(getattr(base, field)))


ORACLE_STEPS, ORACLE_ITERATIONS = 10, 30
ORACLE_ACTIONS = np.asarray(jax.random.uniform(jax.random.PRNGKey(1), (ORACLE_STEPS, 8), minval=-1, maxval=1))


def _c_rollout(env, k, qpos, qvel, edit=lambda m: None, body=None, actions=ORACLE_ACTIONS):
    """qpos after each of `actions` (brax's 5 physics steps each) by mj_step on the C model of MJX
    body `env` with body `body` (default the torso) scaled by k (mj_setConst) and `edit(model)`
    applied, both solvers converged."""
    import mujoco

    from jcpl_jax.envs.mjx import scaled_mj_model

    sys = env._brax.sys
    m = scaled_mj_model(sys.mj_model, env.torso_index if body is None else body, k)
    edit(m)
    m.opt.iterations = m.opt.ls_iterations = ORACLE_ITERATIONS
    m.opt.disableflags = int(sys.opt.disableflags)
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = qpos, qvel
    out = []
    for a in actions:
        d.ctrl[:] = a
        for _ in range(5):  # brax's n_frames
            mujoco.mj_step(m, d)
        out.append(d.qpos.copy())
    return np.array(out)


# each feature alone, the paper's torso masses at both ends of C_eval, and all at once
FEATURE_CASES = ({}, {"gravity": -4.0}, {"friction": 0.2}, {"viscosity": 2.0}, {"mass_torso": 1.0},
                 {"mass_torso": 100.0}, {"gravity": -15.0, "friction": 3.0, "viscosity": 0.5, "mass_torso": 40.0})


def test_each_carl_feature_follows_mujoco_c_and_one_vmapped_call_steps_them_all():
    """CARL's Ant features (gravity, friction, viscosity, torso mass) as one context vector: seven
    instances, each feature changed alone (the torso at masses 1 and 100) and all at once, rolled out
    by one vmapped call for 10 env steps (50 physics steps) against mj_step on the C model with the
    same change (mj_setConst for the mass) from the same state. Both solvers run to convergence (30
    Newton and line-search iterations), so what is compared is the model, not two solver
    implementations' single iteration (the env's own setting, 1 iteration, differs between MJX and C
    by up to ~2e-3 where a contact switches on). Float32 against float64: measured <= 1.4e-6 in qpos;
    tolerance 1e-4; each change moves qpos by > 0.3. (The paper's scalar torso-mass context builds
    the same model: `test_relative_mass_model_equals_mujoco_set_const`.)"""
    from jcpl_jax.envs.ant import Ant

    _features_follow_mujoco_c(Ant(context_features=("gravity", "friction", "viscosity", "mass_torso")),
                              FEATURE_CASES, ORACLE_ACTIONS, moved=0.1)


def _features_follow_mujoco_c(env, cases, actions, moved, atol=1e-4):
    """One vmapped MJX rollout of `env` (an MJX body read from a context vector of its
    `context_features`, one body's mass among them) at each of `cases` ({feature: value}, the rest
    at their defaults) against mj_step on the C model with the same change; each change moves qpos
    by more than `moved`."""
    from mujoco import mjx

    from jcpl_jax.envs import features

    names = env.context_features
    (mass,) = [n for n in names if n.startswith("mass_")]
    body = env.body_names.index(mass[len("mass_"):])
    rows = [{**features.defaults(env.name), **change} for change in cases]
    contexts = jnp.asarray(np.stack([features.vector(env.name, names, r) for r in rows]))

    @jax.jit
    @jax.vmap
    def rollout(c):
        model = env.model(c)
        model = model.replace(opt=model.opt.replace(iterations=ORACLE_ITERATIONS, ls_iterations=ORACLE_ITERATIONS))
        data = env.reset(jax.random.PRNGKey(0), c).physics

        def env_step(data, a):
            data = jax.lax.fori_loop(0, 5, lambda i, d: mjx.step(model, d), data.replace(ctrl=a))
            return data, data.qpos
        return data, jax.lax.scan(env_step, data, jnp.asarray(actions))[1]

    def c_rollout(v, qpos, qvel):
        def edit(m):
            m.opt.gravity[2], m.opt.viscosity = v["gravity"], v["viscosity"]
            m.geom_friction[:, 0] *= v["friction"]  # relative to the model's own (envs.mjx)
        k = v[mass] / features.defaults(env.name)[mass]
        return _c_rollout(env, k, qpos, qvel, edit, body=body, actions=actions)

    start, ours = rollout(contexts)
    for i, row in enumerate(rows):
        qpos, qvel = np.asarray(start.qpos[i], np.float64), np.asarray(start.qvel[i], np.float64)
        theirs = c_rollout(row, qpos, qvel)
        np.testing.assert_allclose(np.asarray(ours[i]), theirs, rtol=0, atol=atol, err_msg=str(cases[i]))
        if i:
            assert np.abs(theirs - c_rollout(rows[0], qpos, qvel)).max() > moved, cases[i]


# each body with one body's mass among its features: the torso's (CARL's scale) or a limb's (kg)
LOCOMOTION_MASS = {"halfcheetah": ("mass_torso", 20.0), "hopper": ("mass_foot", 20.0),
                   "walker2d": ("mass_thigh_left", 8.0)}


@pytest.mark.parametrize("name", sorted(LOCOMOTION_MASS))
def test_halfcheetah_hopper_and_walker2d_features_follow_mujoco_c(name):
    """HalfCheetah, Hopper and Walker2d as the Ant above: gravity, friction (times the model's own),
    viscosity and one body's mass (mj_setConst), each alone and all at once, in one vmapped call,
    against mj_step on the C model. Float32 against float64 over 50 physics steps: up to 1.8e-4
    in qpos with nothing changed (the planar bodies' contacts amplify rounding more than the
    Ant's); tolerance 1e-3, and each change moves qpos by more than 1e-2."""
    mass, value = LOCOMOTION_MASS[name]
    env = envs.make(name)
    env = type(env)(context_features=("gravity", "friction", "viscosity", mass))
    cases = ({}, {"gravity": -4.0}, {"friction": 0.2}, {"viscosity": 20.0}, {mass: value},
             {"gravity": -15.0, "friction": 3.0, "viscosity": 5.0, mass: value})
    actions = np.asarray(jax.random.uniform(jax.random.PRNGKey(1), (ORACLE_STEPS, env.action_size), minval=-1, maxval=1))
    _features_follow_mujoco_c(env, cases, actions, moved=1e-2, atol=1e-3)


def test_carl_features_without_an_mjx_counterpart_are_named():
    from jcpl_jax.envs.ant import Ant
    from jcpl_jax.envs.locomotion import Hopper

    with pytest.raises(ValueError, match="'elasticity' .* has no counterpart in the MJX model; ant's features: gravity"):
        Ant(context_features=("mass_torso", "elasticity"))
    with pytest.raises(ValueError, match="ant has no context feature 'mass_legs'"):
        Ant(context_features=("mass_legs",))
    with pytest.raises(ValueError, match="'ang_damping' .* no counterpart .*hopper's features: gravity"):
        Hopper(context_features=("ang_damping",))
    with pytest.raises(ValueError, match="hopper: one body's mass at a time, got mass_torso, mass_foot"):
        Hopper(context_features=("mass_torso", "mass_foot"))


@pytest.mark.parametrize("name", ["ant", "hopper"])
def test_reset_for_step_is_reset_as_the_step_sees_it(name):
    """The auto-reset's cheaper reset (kinematics, not the whole forward pass) starts episodes the
    step cannot tell from `reset`'s: the same pytree, observation, and 5 steps (25 physics steps)
    bitwise the same at torso masses 1, 10 and 100 (the Ant's free joint, the Hopper's planar
    root). Fields the step recomputes (contacts, accelerations) may differ at the reset itself;
    where the full pass's qacc is not 0 they do."""
    ant = envs.make(name)
    reset, cheap, step = jax.jit(ant.reset), jax.jit(ant.reset_for_step), jax.jit(ant.step)
    actions = jax.random.uniform(jax.random.PRNGKey(9), (5, ant.action_size), minval=-1, maxval=1)
    for i, mass in enumerate((1.0, 10.0, 100.0)):
        c, key = jnp.float32(mass), jax.random.PRNGKey(i)
        full, light = reset(key, c), cheap(key, c)
        assert jax.tree.structure(full) == jax.tree.structure(light)
        assert [x.shape for x in jax.tree.leaves(full)] == [x.shape for x in jax.tree.leaves(light)]
        np.testing.assert_array_equal(light.obs, full.obs)
        assert not np.array_equal(light.physics.qacc, full.physics.qacc)  # really the cheaper pass
        for a in actions:
            full, light = step(full, a, c), step(light, a, c)
            for name, x, y in (("obs", full.obs, light.obs), ("reward", full.reward, light.reward),
                               ("done", full.done, light.done), ("qacc", full.physics.qacc, light.physics.qacc),
                               ("velocity", full.info["forward_velocity"], light.info["forward_velocity"])):
                np.testing.assert_array_equal(y, x, err_msg=f"{name} at mass {mass}")


@functools.cache
def _random_episodes():
    """The Ant under uniform random actions through the auto-reset step that training uses, in one
    vmapped call: 64 instances at torso mass 1, 64 at 100 and 33 over every eval mass, 300 steps.
    -> masses (161,), first-episode returns (161,), and per step (300, 161) forward velocity and
    whether the observation and reward are finite."""
    ant = envs.make("ant")
    masses = jnp.concatenate([jnp.full((64,), 1.0), jnp.full((64,), 100.0),
                              jnp.resize(jnp.asarray(ant.contexts.eval, jnp.float32), (33,))])
    n = masses.shape[0]

    def run(masses):
        state = jax.vmap(ant.reset)(jax.random.split(jax.random.PRNGKey(5), n), masses)

        def body(carry, key):
            state, ret, alive = carry
            ka, kr = jax.random.split(key)
            a = jax.random.uniform(ka, (n, ant.action_size), minval=-1, maxval=1)
            state, reached = jax.vmap(functools.partial(envs.step_auto_reset, ant))(
                state, a, masses, jax.random.split(kr, n))
            ret = ret + jnp.where(alive, reached.reward, 0.0)
            finite = jnp.isfinite(reached.obs).all(-1) & jnp.isfinite(reached.reward)
            return (state, ret, alive & ~reached.done), (reached.info["forward_velocity"], finite)
        (_, ret, _), (velocity, finite) = jax.lax.scan(body, (state, jnp.zeros(n), jnp.ones(n, bool)),
                                                      jax.random.split(jax.random.PRNGKey(6), 300))
        return ret, velocity, finite

    # 300 steps of 161 instances: compiled at XLA's level 1, not the suite's 0 (tests/conftest.py)
    compiled = jax.jit(run).lower(masses).compile(compiler_options={"xla_backend_optimization_level": 1})
    return (np.asarray(masses),) + tuple(np.asarray(x) for x in compiled(masses))


def test_random_policy_scores_differently_at_masses_1_and_100():
    """The context acts on what is scored: with today's model read relative to CARL's default, a
    light torso (c = 1) and a heavy one (c = 100) give the random policy different returns."""
    masses, returns, velocity, _ = _random_episodes()
    light, heavy = returns[masses == 1.0], returns[masses == 100.0]
    diff = light.mean() - heavy.mean()
    spread = np.sqrt(light.var() / light.size + heavy.var() / heavy.size)
    assert abs(diff) > 4 * spread, (light.mean(), heavy.mean(), spread)
    assert np.isfinite(velocity).all() and velocity[:, masses == 1.0].std() > 0  # a velocity is reported


def test_control_env_ignores_the_context():
    """The control's reset and step read the context only through `model` (the one place it acts,
    `envs.mjx`), which gives the control the same model at every torso mass and the Ant not."""
    def same(a, b):
        return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))

    control, ant = envs.make("ant-ignore-context"), envs.make("ant")
    assert same(control.model(jnp.float32(1.0)), control.model(jnp.float32(100.0)))
    assert not same(ant.model(jnp.float32(1.0)), ant.model(jnp.float32(100.0)))


def test_finite_for_every_eval_context_under_vmap(ant):
    """Every eval mass in one vmapped call, episodes ending and restarting (the auto-reset) on the way."""
    masses, _, _, finite = _random_episodes()
    assert set(masses) >= set(ant.contexts.eval) and finite.all()


def test_a_mujoco_that_mjx_cannot_read_is_named_with_the_pin(monkeypatch):
    """mujoco 4.1 dropped a field mujoco-mjx 3.17 reads: the error names both versions and the pin."""
    from brax import envs as brax_envs

    from jcpl_jax.envs import mjx as mjx_lib

    def missing(*args, **kwargs):
        raise AttributeError("'mujoco._structs.MjModel' object has no attribute 'geom_solmix'")

    monkeypatch.setattr(brax_envs, "get_environment", missing)
    mjx_lib.brax_env.cache_clear()
    try:
        with pytest.raises(ImportError, match=r"mujoco \S+ does not fit mujoco-mjx \S+ .*geom_solmix.*"
                                              r"pip install 'mujoco<4\.1,>=4\.0'"):
            envs.make("ant")
    finally:
        mjx_lib.brax_env.cache_clear()  # the next test builds the real Ant again


def test_halfcheetah_trains_and_evaluates_on_two_carl_features_from_the_command_line(tmp_path):
    """`train --env halfcheetah --context-features mass_torso,friction`: a tiny run trains on the
    grid of both features' sets (4 x 4 instances), evaluates where `--eval-contexts` says (the
    default is the 7 x 7 grid of their C_eval, 49 000 env steps at one episode each) and records
    every episode's forward velocity, as the Ant's runs do."""
    from jcpl_jax import train
    from jcpl_jax.config import RunConfig

    grid = envs.contexts_for(RunConfig(env="halfcheetah", context_features=("mass_torso", "friction")))
    np.testing.assert_allclose(grid.eval, [(m, r) for m in 10.0 * 2.0 ** np.arange(-3, 4) for r in 2.0 ** np.arange(-3, 4)])
    out, chosen = tmp_path / "run", [(1.25, 0.125), (10.0, 1.0), (80.0, 8.0)]
    assert train.main(["--env", "halfcheetah", "--context-features", "mass_torso,friction", "--steps", "640",
                       "--learning-starts", "320", "--hidden-sizes", "16", "16", "--batch-size", "16",
                       "--log-every", "320", "--eval-episodes", "1", "--out", str(out),
                       "--eval-contexts", *[str(x) for c in chosen for x in c]]) == 0
    with np.load(out / "scores.npz") as f:
        assert str(f["feature"]) == "mass_torso,friction" and str(f["env"]) == "halfcheetah"
        np.testing.assert_allclose(f["contexts"], chosen)
        np.testing.assert_allclose(f["train_contexts"], grid.train)
        assert f["train_contexts"].shape == (16, 2) and f["interpolation"].tolist() == [False, True, False]
        assert f["returns"].shape == f["forward_velocity"].shape == (1, 3, 1)
        # each episode's mean forward velocity (m/s): a barely trained policy moves, but does not run
        assert np.isfinite(f["forward_velocity"]).all() and 0 < np.abs(f["forward_velocity"]).max() < 5.0


def test_loading_brax_bodies_leaves_no_mujoco_log_in_the_working_directory(tmp_path, monkeypatch):
    """MuJoCo's compiler warns about brax's HalfCheetah file (a deprecated attribute) into
    MUJOCO_LOG.TXT in the working directory: the load keeps that out of the user's folder and
    leaves MuJoCo's warning handler as it found it."""
    import mujoco

    from jcpl_jax.envs import mjx as mjx_lib

    monkeypatch.chdir(tmp_path)
    mjx_lib.brax_env.cache_clear()
    before = mujoco.get_mju_user_warning()
    assert envs.make("halfcheetah").observation_size == 17
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists() and mujoco.get_mju_user_warning() is before
