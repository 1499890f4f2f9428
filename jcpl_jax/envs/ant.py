"""Brax's `ant` on the MJX backend, its context the torso's mass on CARL's scale (default 10).

The torso's mass acts in one of two modes (`--ant-mass`, recorded in config.json):

- `relative` (the default): the torso weighs (c / 10) x the model's own torso (0.48 kg), and its
  inertia tensor is scaled by the same factor k = c / 10 (same shape, denser material), with the
  constants that depend on it recomputed as MuJoCo's `mj_setConst` would (`envs.mjx`, which also
  reads the Ant's other CARL features: gravity, friction, viscosity). CARL's values (default 10,
  train 25...75, eval 1...100) were written for the legacy Brax Ant, whose torso weighed 10 kg;
  read relative to that default they keep their meaning on today's model (k from 0.1 to 10).
- `absolute`: the torso's `body_mass` is *set* to c kilograms, nothing else changes (CARL's
  literal call on today's model). The whole ant weighs 0.91 kg, so the train masses (25-75 kg)
  pin it to the floor: a control, not the paper's intent.

(The paper's Ant, run with the packages of its time, ignored its context: CARL wrote the new system
onto a wrapper while the compiled step kept the inner env's.) `AntIgnoringContext` is the control
for that finding: the same env whose physics ignores the context (the model keeps its own torso),
while agents still receive the context value.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jcpl_jax.contexts import CONTEXT_SETS, ContextSet
from jcpl_jax.envs.mjx import MJXBody


class Ant(MJXBody):
    """Brax `ant` (27-dim observation, 8 actions in [-1, 1]), 1000-step episodes."""

    name = "ant"
    brax_name = "ant"
    excluded_positions = 2  # the torso's x, y
    velocity_metric = "forward_reward"  # brax's forward reward, weight 1: the torso's x velocity
    # healthy 1 + forward velocity - 0.5 |a|^2 (<= 4): with |v_x| <= 10 m/s, twice the fastest
    # brax Ant policies' speed at any budget, |r| <= 15 (divergence flags, `jcpl_jax.divergence`)
    reward_range = (-15.0, 15.0)
    contexts: ContextSet = CONTEXT_SETS["ant"]

    def _with_mass(self, sys, body: int, c: jax.Array, default: float):
        if self.mass == "absolute":  # c kilograms, nothing else changed
            return sys.replace(body_mass=sys.body_mass.at[body].set(jnp.asarray(c, sys.body_mass.dtype)))
        return super()._with_mass(sys, body, c, default)


class AntIgnoringContext(Ant):
    """Control: the physics keeps the model's torso mass whatever the context says."""

    name = "ant-ignore-context"
    physics_uses_context = False
