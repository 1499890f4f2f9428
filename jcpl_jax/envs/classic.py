"""CartPole (continuous force), Pendulum and MountainCar (continuous) in pure JAX, CARL's versions.

Each copies gymnasium's dynamics line by line (float32 here, float64 there), with CARL's resets
and defaults, and takes its context as an argument instead of attributes: by default the paper's
feature (a () scalar), or any of CARL's features of the env (`envs.features`) as a vector,
`CartPole(context_features=("length", "masspole"))` reading a (2,) context in that order. Actions are
in [-1, 1]^|A| for every env; each env scales its own (the pendulum's torque is 2a, the
cart's force 10a, the car's force a * power). `action_scale` is the factor between a and the
env's own action space (gymnasium's Box): 2 for the pendulum's torque, 1 for the cart (CARL's
continuous cart-pole acts in [-1, 1]) and the car; SAC's log pi is in those units (`agent`). `tests/test_classic_envs.py` checks each against
gymnasium on identical states and actions.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from jcpl_jax.contexts import CONTEXT_SETS, ContextSet
import jcpl_jax.envs.features as features
from jcpl_jax.envs.base import EnvState, initial_state, next_state


def _checked(env) -> None:
    """`__post_init__` of each env: its `context_features` are CARL features of it (as a tuple)."""
    object.__setattr__(env, "context_features", features.check(env.name, env.context_features))


@dataclasses.dataclass(frozen=True)
class CartPole:
    """Cart-pole with a continuous force; the paper's context `tau`, the Euler step in seconds.

    State (x, x_dot, theta, theta_dot), also the observation. Force = force_mag * a. The total
    mass and the pole's mass x length follow `masscart`, `masspole` and `length` (gymnasium
    derives them once in its constructor). Reward 1 on
    every step, the terminating one included; terminates when |x| > 2.4 or |theta| > 12 degrees.
    CARL resets all four state variables ~ U(-0.1, 0.1).
    """

    name: str = "cartpole"
    observation_size: int = 4
    action_size: int = 1
    action_scale: float = 1.0  # CARL's continuous cart-pole: action in [-1, 1], force_mag * a
    reward_range: tuple[float, float] = (1.0, 1.0)  # 1 per step
    episode_length: int = 200
    contexts: ContextSet = CONTEXT_SETS["cartpole"]
    context_features: tuple[str, ...] = ("tau",)  # CARL's names (envs.features), the context's order
    x_threshold: float = 2.4
    theta_threshold: float = 12 * 2 * math.pi / 360
    reset_bound: float = 0.1

    __post_init__ = _checked

    def reset(self, key: jax.Array, context: jax.Array) -> EnvState:
        s = jax.random.uniform(key, (4,), jnp.float32, -self.reset_bound, self.reset_bound)
        return initial_state(s, s)

    def step(self, state: EnvState, action: jax.Array, context: jax.Array) -> EnvState:
        p = features.parameters(self.name, self.context_features, context)
        tau = p["tau"]
        x, x_dot, theta, theta_dot = state.physics
        force = p["force_mag"] * jnp.clip(action[0], -1.0, 1.0)
        total_mass = p["masspole"] + p["masscart"]
        polemass_length = p["masspole"] * p["length"]
        cos, sin = jnp.cos(theta), jnp.sin(theta)
        temp = (force + polemass_length * theta_dot**2 * sin) / total_mass
        theta_acc = (p["gravity"] * sin - cos * temp) / (
            p["length"] * (4.0 / 3.0 - p["masspole"] * cos**2 / total_mass)
        )
        x_acc = temp - polemass_length * theta_acc * cos / total_mass
        s = jnp.stack([
            x + tau * x_dot,
            x_dot + tau * x_acc,
            theta + tau * theta_dot,
            theta_dot + tau * theta_acc,
        ])
        terminated = (jnp.abs(s[0]) > self.x_threshold) | (jnp.abs(s[2]) > self.theta_threshold)
        return next_state(state, s, s, 1.0, terminated, self.episode_length)


def _angle_normalize(x: jax.Array) -> jax.Array:
    return ((x + jnp.pi) % (2 * jnp.pi)) - jnp.pi


@dataclasses.dataclass(frozen=True)
class Pendulum:
    """gymnasium's Pendulum-v1; the paper's context `l`, the pole length in metres.

    theta_ddot = 3g/(2l) sin(theta) + 3/(m l^2) u, u = 2a clipped to [-2, 2], Euler step dt;
    theta_dot clipped to [-8, 8]. Reward -(theta^2 + 0.1 theta_dot^2 + 0.001 u^2) with theta
    normalised to [-pi, pi). Never terminates. CARL's `CustomPendulum.reset` draws theta ~ U(-pi, pi),
    theta_dot ~ U(-1, 1) (`uniform(-high, high)`, high = (pi, 1)), as gymnasium does.
    Observation (cos theta, sin theta, theta_dot).
    """

    name: str = "pendulum"
    observation_size: int = 3
    action_size: int = 1
    action_scale: float = 2.0  # gymnasium's Box(-max_torque, max_torque): the torque is 2a
    # -(theta^2 + 0.1 thdot^2 + 0.001 u^2): at worst all three at their maxima, at best 0 (upright, still)
    reward_range: tuple[float, float] = (-(math.pi**2 + 0.1 * 8.0**2 + 0.001 * 2.0**2), 0.0)
    episode_length: int = 200
    contexts: ContextSet = CONTEXT_SETS["pendulum"]
    context_features: tuple[str, ...] = ("l",)  # CARL's names (envs.features), the context's order
    max_torque: float = 2.0

    __post_init__ = _checked

    @staticmethod
    def observe(physics: jax.Array) -> jax.Array:
        th, thdot = physics
        return jnp.stack([jnp.cos(th), jnp.sin(th), thdot])

    def reset(self, key: jax.Array, context: jax.Array) -> EnvState:
        p = features.parameters(self.name, self.context_features, context)
        high = jnp.array([p["initial_angle_max"], p["initial_velocity_max"]], jnp.float32)
        s = jax.random.uniform(key, (2,), jnp.float32, -high, high)  # (theta, theta_dot)
        return initial_state(s, self.observe(s))

    def step(self, state: EnvState, action: jax.Array, context: jax.Array) -> EnvState:
        p = features.parameters(self.name, self.context_features, context)
        g, m, l, dt, max_speed = p["g"], p["m"], p["l"], p["dt"], p["max_speed"]
        th, thdot = state.physics
        u = jnp.clip(self.max_torque * action[0], -self.max_torque, self.max_torque)
        costs = _angle_normalize(th) ** 2 + 0.1 * thdot**2 + 0.001 * u**2
        new_thdot = thdot + (3 * g / (2 * l) * jnp.sin(th) + 3.0 / (m * l**2) * u) * dt
        new_thdot = jnp.clip(new_thdot, -max_speed, max_speed)
        s = jnp.stack([th + new_thdot * dt, new_thdot])
        return next_state(state, s, self.observe(s), -costs, False, self.episode_length)


@dataclasses.dataclass(frozen=True)
class MountainCar:
    """gymnasium's MountainCarContinuous-v0 with CARL's defaults; the paper's context `power` (raw).

    velocity += a * power - 0.0025 cos(3 position), clipped to [-0.07, 0.07]; position clipped
    to [-1.2, 0.6] (velocity zeroed at the left wall). Terminates when position >= 0.5 (CARL's
    goal; gymnasium's is 0.45) and velocity >= 0, with reward +100; every step costs 0.1 a^2.
    Resets position ~ U(-0.6, -0.4), velocity 0 (CARL's `*_start` features). Observation
    (position, velocity).
    """

    name: str = "mountaincar"
    observation_size: int = 2
    action_size: int = 1
    action_scale: float = 1.0  # gymnasium's Box(-1, 1)
    reward_range: tuple[float, float] = (-0.1, 100.0)  # the action cost 0.1 a^2; the goal's +100 less that step's cost
    episode_length: int = 999
    contexts: ContextSet = CONTEXT_SETS["mountaincar"]
    context_features: tuple[str, ...] = ("power",)  # CARL's names (envs.features), the context's order

    __post_init__ = _checked

    def reset(self, key: jax.Array, context: jax.Array) -> EnvState:
        p = features.parameters(self.name, self.context_features, context)
        position = jax.random.uniform(key, (), jnp.float32, p["min_position_start"], p["max_position_start"])
        if {"min_velocity_start", "max_velocity_start"} & set(self.context_features):
            # a key of its own, so the position drawn is the one the paper's env draws
            velocity = jax.random.uniform(jax.random.fold_in(key, 1), (), jnp.float32,
                                          p["min_velocity_start"], p["max_velocity_start"])
        else:
            velocity = jnp.full((), p["min_velocity_start"], jnp.float32)  # U(0, 0) at the defaults
        s = jnp.stack([position, velocity])
        return initial_state(s, s)

    def step(self, state: EnvState, action: jax.Array, context: jax.Array) -> EnvState:
        p = features.parameters(self.name, self.context_features, context)
        position, velocity = state.physics
        force = jnp.clip(action[0], -1.0, 1.0)
        velocity = velocity + force * p["power"] - 0.0025 * jnp.cos(3 * position)
        velocity = jnp.clip(velocity, -p["max_speed"], p["max_speed"])
        position = jnp.clip(position + velocity, p["min_position"], p["max_position"])
        velocity = jnp.where((position == p["min_position"]) & (velocity < 0), 0.0, velocity)
        terminated = (position >= p["goal_position"]) & (velocity >= p["goal_velocity"])
        reward = jnp.where(terminated, 100.0, 0.0) - 0.1 * action[0] ** 2
        s = jnp.stack([position, velocity])
        return next_state(state, s, s, reward, terminated, self.episode_length)
