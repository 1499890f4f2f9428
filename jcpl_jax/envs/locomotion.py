"""Brax's HalfCheetah, Hopper and Walker2d on MJX, with CARL's context features (`envs.features`;
how each acts: `envs.mjx`). Episodes, rewards and termination are brax's: HalfCheetah never
terminates; Hopper and Walker2d end where brax calls them unhealthy (the torso too low or tilted).
Their default context feature is the torso's mass on CARL's scale (default 10: c / 10 x the
model's torso), with context sets by `features.context_set`'s rule."""

from __future__ import annotations

import jcpl_jax.envs.features as features
from jcpl_jax.envs.mjx import MJXBody


class _Planar(MJXBody):
    """A planar walker: brax leaves the torso's x out of the observation and reports its velocity
    as `x_velocity`; a subclass names its brax env and its reward's range."""

    excluded_positions = 1
    velocity_metric = "x_velocity"

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        cls.brax_name = cls.name
        cls.contexts = features.context_set(cls.name, features.WALKER_FEATURE)


class HalfCheetah(_Planar):
    """Brax `halfcheetah` (17-dim observation, 6 actions in [-1, 1]), 1000-step episodes."""

    name = "halfcheetah"
    # forward velocity - 0.1 |a|^2 (|a|^2 <= 6): with |v_x| <= 25 m/s, twice the fastest brax
    # HalfCheetah policies' speed, |r| <= 26 (divergence flags)
    reward_range = (-26.0, 26.0)


class Hopper(_Planar):
    """Brax `hopper` (11-dim observation, 3 actions in [-1, 1]), up to 1000 steps per episode."""

    name = "hopper"
    reward_range = (-11.0, 11.0)  # forward velocity + healthy 1 - 0.001 |a|^2, |v_x| <= 10 m/s


class Walker2d(_Planar):
    """Brax `walker2d` (17-dim observation, 6 actions in [-1, 1]), up to 1000 steps per episode."""

    name = "walker2d"
    reward_range = (-11.0, 11.0)  # as the Hopper's
