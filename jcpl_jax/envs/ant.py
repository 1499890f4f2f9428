"""Brax's `ant` on the MJX backend, its context the torso body's mass in kg.

How the context maps onto the model lives in one place, `Ant.model`: the torso body's
`body_mass` is *set* to the context value (absolute kilograms, as CARL sets it), nothing else
changes. The MJX model's own torso weighs about 0.48 kg, so every paper context (1 to 100 kg)
is far heavier than the model's default; the `default` agent trains at CARL's default, 10 kg.
Only `body_mass` changes (CARL changes only the mass as well): the inertia tensor and MuJoCo's
derived constants (`body_invweight0`, used to scale constraint softness) keep the model's values.

The model is rebuilt from the context inside every traced `reset`/`step`, so under `vmap` each
instance carries its own mass; `tests/test_ant.py` reads it back per instance and checks that the
physics feels it. (The paper's Ant, run with the packages of its time, ignored its context: CARL
wrote the new system onto a wrapper while the compiled step kept the inner env's.)

`AntIgnoringContext` is the control for that finding: the same env whose physics ignores the
context (the model keeps its own torso mass), while agents still receive the context value.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import io
import warnings

import jax
import jax.numpy as jnp

from jcpl_jax.contexts import CONTEXT_SETS, ContextSet
from jcpl_jax.envs.base import EnvState, initial_state, next_state


@functools.lru_cache(maxsize=None)
def _brax_ant():
    """Brax's Ant on MJX, built once per process (loading the MJCF takes seconds)."""
    # mujoco-mjx prints "Failed to import warp" when the optional warp backend is absent, and brax
    # warns that it is unmaintained; neither concerns the MJX (JAX) pipeline used here.
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Brax System, piplines")
        from brax import envs as brax_envs

        return brax_envs.get_environment("ant", backend="mjx")


class Ant:
    """Brax `ant` (27-dim observation, 8 actions in [-1, 1]), 1000-step episodes."""

    name = "ant"
    episode_length = 1000
    action_scale = 1.0  # brax's ant: ctrl in [-1, 1], the motors' gear does the rest
    contexts: ContextSet = CONTEXT_SETS["ant"]
    physics_uses_context = True

    def __init__(self):
        self._brax = _brax_ant()
        # brax's `observation_size` runs a reset op by op (~30 s on a CPU); tracing one is instant
        obs = jax.eval_shape(self._brax.reset, jax.random.PRNGKey(0)).obs
        self.observation_size = int(obs.shape[-1])
        self.action_size = int(self._brax.action_size)
        names = [self._brax.sys.mj_model.body(i).name for i in range(self._brax.sys.mj_model.nbody)]
        self.torso_index = names.index("torso")
        self.model_torso_mass = float(self._brax.sys.body_mass[self.torso_index])  # ~0.48 kg

    def model(self, context: jax.Array):
        """The brax/MJX system for torso mass `context` (kg): the one place the context acts."""
        sys = self._brax.sys
        if not self.physics_uses_context:
            return sys
        mass = sys.body_mass.at[self.torso_index].set(jnp.asarray(context, sys.body_mass.dtype))
        return sys.replace(body_mass=mass)

    def _brax_env(self, context: jax.Array):
        # Brax envs read `self.sys`; a shallow copy holding this context's system lets brax's
        # own reset/step (rewards, termination, observation) run unchanged inside the trace.
        env = copy.copy(self._brax)
        env.sys = self.model(context)
        return env

    def reset(self, key: jax.Array, context: jax.Array) -> EnvState:
        s = self._brax_env(context).reset(key)
        return initial_state(s.pipeline_state, s.obs)

    def step(self, state: EnvState, action: jax.Array, context: jax.Array) -> EnvState:
        from brax.envs.base import State as BraxState

        s = BraxState(
            pipeline_state=state.physics, obs=state.obs, reward=state.reward,
            done=state.terminated.astype(jnp.float32), metrics={},
        )
        s = self._brax_env(context).step(s, jnp.clip(action, -1.0, 1.0))
        return next_state(state, s.pipeline_state, s.obs, s.reward, s.done > 0, self.episode_length)

    def __hash__(self):  # static under jit: all instances of a class behave the same
        return hash(type(self))

    def __eq__(self, other):
        return type(self) is type(other)


class AntIgnoringContext(Ant):
    """Control: the physics keeps the model's torso mass whatever the context says."""

    name = "ant-ignore-context"
    physics_uses_context = False
