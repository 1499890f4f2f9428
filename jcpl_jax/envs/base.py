"""The `ContextualEnv` contract, the episode state every env returns, and auto-reset.

An env is a pair of pure functions over an `EnvState` pytree; the context is an argument of both,
so one vmapped call steps instances of different contexts:

    state = env.reset(key, context)            # context: () float32, in the feature's unit ((d,)
                                               # for d features: envs.features)
    state = env.step(state, action, context)   # action: (action_size,) in [-1, 1]
    state = env.reset_for_step(key, context)   # optional: a cheaper reset for auto-reset that
                                               # `step` cannot tell from `reset`

`step` ends an episode in one of two ways, kept apart because SAC treats them differently:
`terminated` (the MDP ended: no bootstrap) and `truncated` (the time limit `episode_length` was
reached: bootstrap from the final observation).
"""

from __future__ import annotations

from typing import Any, Protocol

import jax
import jax.numpy as jnp
from flax import struct

from jcpl_jax.contexts import ContextSet


@struct.dataclass
class EnvState:
    """State of one env instance. All fields are arrays, so instances stack under vmap."""

    physics: Any  # env-specific pytree (e.g. (theta, theta_dot) for the pendulum)
    obs: jax.Array  # (observation_size,) float32, the observation of `physics`
    reward: jax.Array  # () float32, reward of the step that led here (0 after reset)
    terminated: jax.Array  # () bool, the episode ended in a terminal state
    truncated: jax.Array  # () bool, the episode reached the time limit
    time: jax.Array  # () int32, steps taken in this episode
    episode_return: jax.Array  # () float32, undiscounted return of this episode so far
    info: dict  # env-specific () float32 per-step measures (Ant: forward_velocity, m/s); {} for most

    @property
    def done(self) -> jax.Array:
        return self.terminated | self.truncated


def initial_state(physics: Any, obs: jax.Array, info: dict | None = None) -> EnvState:
    """The state right after a reset (`info`: the env's per-step measures, zeros)."""
    return EnvState(
        physics=physics,
        obs=obs,
        reward=jnp.zeros((), jnp.float32),
        terminated=jnp.zeros((), bool),
        truncated=jnp.zeros((), bool),
        time=jnp.zeros((), jnp.int32),
        episode_return=jnp.zeros((), jnp.float32),
        info={} if info is None else info,
    )


def next_state(
    state: EnvState, physics: Any, obs: jax.Array, reward: jax.Array, terminated: jax.Array,
    episode_length: int, info: dict | None = None,
) -> EnvState:
    """The bookkeeping every env's `step` shares: time limit and return (`info`: this step's measures)."""
    time = state.time + 1
    reward = jnp.asarray(reward, jnp.float32)
    return EnvState(
        physics=physics,
        obs=obs,
        reward=reward,
        terminated=jnp.asarray(terminated, bool),
        truncated=time >= episode_length,
        time=time,
        episode_return=state.episode_return + reward,
        info={} if info is None else info,
    )


class ContextualEnv(Protocol):
    """What every env provides. `context` is a () float32 array in `contexts.unit` (a (d,) vector
    for a built-in env built with d `context_features`)."""

    name: str
    observation_size: int
    action_size: int
    action_scale: float  # the env's own action space is action_scale * [-1, 1] (log pi's units)
    reward_range: tuple[float, float]  # (min, max) of the reward per step (divergence flags)
    episode_length: int
    contexts: ContextSet  # the paper's context sets and the default context

    def reset(self, key: jax.Array, context: jax.Array) -> EnvState: ...

    def step(self, state: EnvState, action: jax.Array, context: jax.Array) -> EnvState: ...


def reset_for_step(env: ContextualEnv, key: jax.Array, context: jax.Array) -> EnvState:
    """A new episode's first state, to be stepped: the env's `reset_for_step` where it has one (the
    same state in everything `step` reads, computed more cheaply: Ant's skips an MJX forward
    pass), else its `reset`."""
    return getattr(env, "reset_for_step", env.reset)(key, context)


def step_auto_reset(
    env: ContextualEnv, state: EnvState, action: jax.Array, context: jax.Array, key: jax.Array
) -> tuple[EnvState, EnvState]:
    """One step that starts a new episode (with `key`) where the current one ends.

    Returns `(state to act on next, state the step reached)`. The second keeps everything about
    the transition that a reset would erase: its `obs` is s' (the final observation of an
    episode that ended here, which SAC needs to bootstrap through truncation), its `reward`,
    `terminated` and `truncated`, and the finished episode's `episode_return` and length `time`.

    The reset is computed every step and selected with `where` (no `lax.cond`, which a vmapped
    predicate would turn into both branches anyway); an env whose reset costs much (Ant's MJX
    forward pass) provides `reset_for_step`, the same state in everything `step` reads.
    """
    reached = env.step(state, action, context)
    fresh = reset_for_step(env, key, context)
    follow = jax.tree.map(lambda f, r: jnp.where(reached.done, f, r), fresh, reached)
    return follow, reached
