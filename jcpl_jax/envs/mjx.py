"""Brax's bodies on the MJX backend as contextual envs: what the Ant, HalfCheetah, Hopper and
Walker2d share. `MJXBody.model` is the one place a context acts on a body's brax/MJX system.

Each reads any of its CARL features (`envs.features`) from a context vector, in the order of its
`context_features`; the features it does not read keep the model's values:

- `gravity`: `opt.gravity`'s z (m/s^2);
- `friction`: every geom's sliding friction times c (CARL's default 1 is the model's own; the
  bodies' geoms differ, so CARL's setting of all of them to c would change the default model);
- `viscosity`: `opt.viscosity` (Pa s), with MuJoCo's fluid forces switched on (they add 0 at 0);
- `mass_<body>`: that body's mass and inertia tensor times k = c / the feature's default (same
  shape, denser material; `mass_torso`'s default is 10 on CARL's scale, the other bodies' defaults
  are the model's masses, so there c is in kg). Changed with k, exactly as MuJoCo's `mj_setConst`
  would recompute them (the tests check each against the C library): `body_mass` and
  `body_inertia` of the body; `body_subtreemass` of it and every body above it; `body_invweight0`
  and `dof_invweight0` (which scale the contacts' and joints' constraint softness), `dof_M0` and
  `actuator_acc0`. Geometry, joints, actuators and `stat.meaninertia` (which `mj_setConst` leaves
  alone as well) keep the model's values. One body's mass at a time.

The derived constants need M(qpos0)^-1, which depends on k. M(k) = M0 + (k - 1) Mb, where Mb is the
body's own contribution (linear in its mass and inertia); the generalised eigenvectors V of
(Mb, M0) diagonalise both (V^T M0 V = I, V^T Mb V = diag(lam)), so M(k)^-1 = V diag(w) V^T with
w = 1 / (1 + (k - 1) lam). Every constant is then a small fixed matrix (computed once on the host,
in float64, with the C library) times w: no inverse inside the traced step. (Two bodies scaled at
once would need both eigenbases at once: refused.)

The model is rebuilt from the context inside every traced `reset`/`step`, so under `vmap` each
instance carries its own physics. Each step reports `info["forward_velocity"]`: the torso's x
velocity (m/s, brax's own metric), so the evaluation can tell moving from standing.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import io
import warnings

import jax
import jax.numpy as jnp
import numpy as np

import jcpl_jax.envs.features as features
from jcpl_jax.contexts import ContextSet
from jcpl_jax.envs.base import EnvState, initial_state, next_state


@functools.lru_cache(maxsize=None)
def brax_env(name: str):
    """Brax's env `name` on MJX, built once per process (loading the MJCF takes seconds)."""
    # mujoco-mjx prints "Failed to import warp" when the optional warp backend is absent, brax
    # warns that it is unmaintained, and MuJoCo's compiler warns (into MUJOCO_LOG.TXT in the working
    # directory) that brax's HalfCheetah file uses a deprecated attribute (`settotalmass`); none
    # concerns the MJX (JAX) pipeline used here.
    import mujoco

    previous = mujoco.get_mju_user_warning()
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Brax System, piplines")
        mujoco.set_mju_user_warning(lambda message: None)
        from brax import envs as brax_envs

        try:
            return brax_envs.get_environment(name, backend="mjx")
        except AttributeError as err:  # mjx.put_model reads MjModel fields by name (4.1 dropped geom_solmix)
            from importlib import metadata

            from packaging.requirements import Requirement

            # a metadata without the pin (not installed by pip) must not hide `err` under an IndexError
            pin = next((str(r.specifier) for r in map(Requirement, metadata.requires("jcpl_jax") or [])
                        if r.name == "mujoco"), "")
            raise ImportError(f"mujoco {metadata.version('mujoco')} does not fit mujoco-mjx "
                              f"{metadata.version('mujoco-mjx')} ({err}); pip install 'mujoco{pin}', "
                              "the version jcpl_jax pins") from err
        finally:
            mujoco.set_mju_user_warning(previous)


def scaled_mj_model(mj_model, body: int, k: float):
    """A copy of a MuJoCo C model with body `body`'s mass and inertia times k, constants recomputed."""
    import mujoco

    m = copy.deepcopy(mj_model)
    m.body_mass[body] *= k
    m.body_inertia[body] *= k
    mujoco.mj_setConst(m, mujoco.MjData(m))
    return m


@functools.lru_cache(maxsize=None)
def mass_scaling(name: str, body: int) -> dict[str, np.ndarray]:
    """Host-side (float64, MuJoCo C) matrices that give every mass-derived constant of brax's body
    `name` as a function of w = 1 / (1 + (k - 1) lam), for body `body`'s mass and inertia times k."""
    import mujoco
    import scipy.linalg

    mj = brax_env(name).sys.mj_model
    nv = mj.nv

    def mass_matrix(m):
        d = mujoco.MjData(m)
        d.qpos[:] = m.qpos0
        mujoco.mj_forward(m, d)
        full = np.zeros((nv, nv))
        mujoco.mj_fullM(m, d, full)
        return full, d

    m0, d0 = mass_matrix(mj)
    mb = mass_matrix(scaled_mj_model(mj, body, 2.0))[0] - m0  # the body's share of M, at k = 1
    lam, v = scipy.linalg.eigh(mb, m0)  # v.T m0 v = I, v.T mb v = diag(lam)

    # body_invweight0[b] = (mean diag of Jp M^-1 Jp^T, mean diag of Jr M^-1 Jr^T), Jp/Jr the
    # translational/rotational Jacobians of the body's centre of mass; 0 for the world
    body_rows = np.zeros((mj.nbody, 2, nv))
    for b in range(1, mj.nbody):
        jp, jr = np.zeros((3, nv)), np.zeros((3, nv))
        mujoco.mj_jacBodyCom(mj, d0, jp, jr, b)
        body_rows[b, 0] = np.sum((jp @ v) ** 2, 0) / 3
        body_rows[b, 1] = np.sum((jr @ v) ** 2, 0) / 3
    # dof_invweight0: diag of M^-1, averaged over the translational and rotational dofs of a free joint
    dof_rows = v ** 2  # (nv, nv): diag(M^-1) = dof_rows @ w
    for j in range(mj.njnt):
        if mj.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            a = mj.jnt_dofadr[j]
            dof_rows[a:a + 3] = dof_rows[a:a + 3].mean(0)
            dof_rows[a + 3:a + 6] = dof_rows[a + 3:a + 6].mean(0)
    # actuator_acc0[i] = |M^-1 moment_i|, moment_i = gear at the actuated joint's dof
    moments = np.zeros((mj.nu, nv))
    for i in range(mj.nu):
        moments[i, mj.jnt_dofadr[mj.actuator_trnid[i, 0]]] = mj.actuator_gear[i, 0]
    ancestors = np.zeros(mj.nbody)  # the body and every body above it carry its mass in their subtree
    b = body
    while True:
        ancestors[b] = 1.0
        if b == 0:
            break
        b = mj.body_parentid[b]
    return dict(lam=lam, v=v, moments_v=moments @ v, body_rows=body_rows, dof_rows=dof_rows,
                dof_m0=np.diag(m0), dof_mt=np.diag(mb), ancestors=ancestors)


def _kinematics_init(sys, q: jax.Array, qd: jax.Array):
    """brax.mjx.pipeline.init with `mjx.kinematics` for `mjx.forward`: the same pipeline state in
    positions and orientations; velocities (xd) 0 and the rest as `mjx.make_data` leaves it."""
    from brax.base import Motion, Transform
    from brax.mjx.base import State as PipelineState
    from brax.mjx.pipeline import _reformat_contact
    from mujoco import mjx

    data = mjx.kinematics(sys, mjx.make_data(sys).replace(qpos=q, qvel=qd))
    contact = data._impl.contact if hasattr(data, "_impl") else data.contact  # as brax's step
    zeros = jnp.zeros((sys.mj_model.nbody - 1, 3), jnp.float32)
    return PipelineState(q=data.qpos, qd=data.qvel, x=Transform(pos=data.xpos[1:], rot=data.xquat[1:]),
                         xd=Motion(vel=zeros, ang=zeros),
                         **dict(data.__dict__, contact=_reformat_contact(sys, contact)))


class MJXBody:
    """One of brax's bodies (`brax_name`) on MJX, actions in [-1, 1] (the motors' gear does the
    rest), `episode_length`-step episodes with brax's rewards and termination."""

    name: str
    brax_name: str
    excluded_positions: int  # leading entries of q that brax leaves out of the observation (x; Ant: x, y)
    velocity_metric: str  # brax's metric that is the torso's forward velocity (m/s)
    reward_range: tuple[float, float]
    contexts: ContextSet
    episode_length = 1000
    action_scale = 1.0
    physics_uses_context = True

    def __init__(self, mass: str = "relative", context_features: tuple[str, ...] = ("mass_torso",),
                 contexts: ContextSet | None = None):
        self.mass = mass  # "relative", or (Ant only) "absolute" (envs.ANT_MASS_MODES)
        self.context_features = features.check(self.name, context_features)  # the context vector's order
        scaled = [n for n in self.context_features if n.startswith("mass_")]
        if len(scaled) > 1:
            raise ValueError(f"{self.name}: one body's mass at a time, got {', '.join(scaled)} (the derived "
                             f"constants follow one scaled body: jcpl_jax.envs.mjx)")
        if contexts is not None:  # another feature's sets (envs.make)
            self.contexts = contexts
        self._brax = brax_env(self.brax_name)
        # brax observes q (less its excluded leading positions) and qd (its `_get_obs`); brax's own
        # `observation_size` runs a reset op by op, and even tracing one takes ~1.2 s of host time
        # per process (a test checks this against the traced reset)
        sys = self._brax.sys
        self.observation_size = sys.nq - self.excluded_positions + sys.nv
        self.action_size = int(self._brax.action_size)
        self.body_names = [sys.mj_model.body(i).name for i in range(sys.mj_model.nbody)]
        self.model_masses = np.asarray(sys.body_mass)  # (nbody,) kg, the model's own
        self.torso_index = self.body_names.index("torso")
        self.model_torso_mass = float(self.model_masses[self.torso_index])

    def model(self, context: jax.Array):
        """The brax/MJX system for `context` (the scalar of one feature, or the vector of
        `context_features`): the one place the context acts."""
        sys = self._brax.sys
        if not self.physics_uses_context:
            return sys
        value = features.selected(self.context_features, context)  # the model's own values for the rest
        if "gravity" in value:
            sys = sys.replace(opt=sys.opt.replace(gravity=sys.opt.gravity.at[2].set(value["gravity"])))
        if "friction" in value:
            sys = sys.replace(geom_friction=sys.geom_friction.at[:, 0].multiply(value["friction"]))
        if "viscosity" in value:  # the fluid forces are a static switch of the model: on, they add 0 at 0
            opt = sys.opt.replace(viscosity=jnp.asarray(value["viscosity"], jnp.float32),
                                  _impl=sys.opt._impl.replace(has_fluid_params=True))
            sys = sys.replace(opt=opt)
        for name, c in value.items():
            if name.startswith("mass_"):
                sys = self._with_mass(sys, self.body_names.index(name[len("mass_"):]), c,
                                      features.defaults(self.name)[name])
        return sys

    def _with_mass(self, sys, body: int, c: jax.Array, default: float):
        """`sys` with body `body`'s mass and inertia times c / default, its constants following."""
        m = {name: jnp.asarray(x, jnp.float32) for name, x in mass_scaling(self.brax_name, body).items()}
        k = jnp.asarray(c, jnp.float32) / default
        w = 1.0 / (1.0 + (k - 1.0) * m["lam"])  # (nv,) eigenvalues of M(k)^-1 in V's basis
        return sys.replace(
            body_mass=sys.body_mass.at[body].multiply(k),
            body_inertia=sys.body_inertia.at[body].multiply(k),
            body_subtreemass=sys.body_subtreemass + (k - 1.0) * float(self.model_masses[body]) * m["ancestors"],
            body_invweight0=m["body_rows"] @ w,
            dof_invweight0=m["dof_rows"] @ w,
            dof_M0=m["dof_m0"] + (k - 1.0) * m["dof_mt"],
            actuator_acc0=jnp.linalg.norm((m["moments_v"] * w) @ m["v"].T, axis=-1),
        )

    def _brax_env(self, context: jax.Array):
        # Brax envs read `self.sys`; a shallow copy holding this context's system lets brax's
        # own reset/step (rewards, termination, observation) run unchanged inside the trace.
        env = copy.copy(self._brax)
        env.sys = self.model(context)
        return env

    def reset(self, key: jax.Array, context: jax.Array) -> EnvState:
        return self._reset(self._brax_env(context), key)

    def reset_for_step(self, key: jax.Array, context: jax.Array) -> EnvState:
        """`reset(key, context)` as the next `step` sees it, for the auto-reset of every step.

        Brax's own reset (the same noise, same key, same observation), with MuJoCo's kinematics
        only (positions and orientations: the normalised free-joint quaternion, the torso position
        brax's velocity reward starts from) in place of the full forward pass its `pipeline_init`
        runs. Everything else that pass computes (contacts, constraints, accelerations) is
        recomputed by the step before it is read, and the solver's warm start is 0 in both, so
        every step from this state is bitwise the one from `reset`'s (the tests check it). It keeps
        one of the two MJX forward passes out of every env step: the auto-reset's, computed each
        step for every instance and kept only where an episode ended.
        """
        brax_env = self._brax_env(context)
        brax_env.pipeline_init = functools.partial(_kinematics_init, brax_env.sys)  # shadows the method
        return self._reset(brax_env, key)

    @staticmethod
    def _reset(brax_env, key: jax.Array) -> EnvState:
        s = brax_env.reset(key)
        return initial_state(s.pipeline_state, s.obs, {"forward_velocity": jnp.zeros((), jnp.float32)})

    def step(self, state: EnvState, action: jax.Array, context: jax.Array) -> EnvState:
        from brax.envs.base import State as BraxState

        zero = jnp.zeros((), jnp.float32)
        s = BraxState(
            pipeline_state=state.physics, obs=state.obs, reward=state.reward,
            done=state.terminated.astype(jnp.float32), metrics={self.velocity_metric: zero},
        )
        s = self._brax_env(context).step(s, jnp.clip(action, -1.0, 1.0))
        return next_state(state, s.pipeline_state, s.obs, s.reward, s.done > 0, self.episode_length,
                          {"forward_velocity": s.metrics[self.velocity_metric]})

    def __hash__(self):  # static under jit: instances of a class, mass mode and features behave the same
        return hash((type(self), self.mass, self.context_features))

    def __eq__(self, other):
        return type(self) is type(other) and (self.mass, self.context_features) == (other.mass, other.context_features)
