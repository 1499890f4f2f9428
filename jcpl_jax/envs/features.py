"""CARL's context features of each env: names, defaults and bounds, as data.

A feature is a physical parameter an env can read from its context instead of using its default.
The names, defaults and bounds are CARL's (`carl/envs/gymnasium/classic_control/carl_*.py`); the
bounds are inclusive, as CARL's `UniformFloatContextFeature` samples them. An env built with
`context_features=("g", "l")` reads a (2,) context vector in that order and every other feature at
its default; with one feature its context is a () scalar, as the paper's envs have it.

    features.of("pendulum")            # the env's features, in CARL's order
    features.defaults("pendulum")      # {name: default}
    features.check("pendulum", ("g", "l"))   # the names as a tuple, or ValueError naming the bad one
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np


@dataclasses.dataclass(frozen=True)
class Feature:
    """One context feature: CARL's name and default, its bounds (inclusive) and what it is."""

    name: str
    default: float
    lower: float
    upper: float
    description: str
    unit: str = ""

    def check(self, value: float, env: str) -> None:
        """Raises ValueError naming env, feature and value if `value` is not finite or out of bounds."""
        if not math.isfinite(value) or not (self.lower <= value <= self.upper):
            raise ValueError(f"{env}: context feature '{self.name}' ({self.description}) must be finite and lie "
                             f"in [{self.lower}, {self.upper}], got {value}")


_INF = math.inf

FEATURES: dict[str, tuple[Feature, ...]] = {
    "pendulum": (
        # CARL bounds `max_speed` by (-inf, inf); a negative limit would clip every velocity to a sign flip
        Feature("max_speed", 8.0, -_INF, _INF, "angular velocity limit", "rad/s"),
        Feature("dt", 0.05, 0.0, _INF, "integration time step", "s"),
        Feature("g", 10.0, 0.0, _INF, "gravitational acceleration", "m/s^2"),
        Feature("m", 1.0, 1e-6, _INF, "pole mass", "kg"),
        Feature("l", 1.0, 1e-6, _INF, "pole length", "m"),
        Feature("initial_angle_max", math.pi, 0.0, _INF, "reset angle drawn from U(-this, this)", "rad"),
        Feature("initial_velocity_max", 1.0, 0.0, _INF, "reset velocity drawn from U(-this, this)", "rad/s"),
    ),
    "cartpole": (
        Feature("gravity", 9.8, 0.1, _INF, "gravitational acceleration", "m/s^2"),
        Feature("masscart", 1.0, 0.1, 10.0, "cart mass", "kg"),
        Feature("masspole", 0.1, 0.01, 1.0, "pole mass", "kg"),
        Feature("length", 0.5, 0.05, 5.0, "half the pole's length", "m"),
        Feature("force_mag", 10.0, 1.0, 100.0, "force at action 1", "N"),
        Feature("tau", 0.02, 0.002, 0.2, "integration time step", "s"),
    ),
    "mountaincar": (
        Feature("min_position", -1.2, -_INF, _INF, "left wall"),
        Feature("max_position", 0.6, -_INF, _INF, "right wall"),
        Feature("max_speed", 0.07, 0.0, _INF, "velocity limit (per step)"),
        Feature("goal_position", 0.5, -_INF, _INF, "goal position (CARL's; gymnasium's is 0.45)"),
        Feature("goal_velocity", 0.0, -_INF, _INF, "least velocity at the goal"),
        Feature("power", 0.0015, -_INF, _INF, "engine power (velocity change at action 1)"),
        Feature("min_position_start", -0.6, -_INF, _INF, "reset position drawn from U(this, max_position_start)"),
        Feature("max_position_start", -0.4, -_INF, _INF, "reset position drawn from U(min_position_start, this)"),
        Feature("min_velocity_start", 0.0, -_INF, _INF, "reset velocity drawn from U(this, max_velocity_start)"),
        Feature("max_velocity_start", 0.0, -_INF, _INF, "reset velocity drawn from U(min_velocity_start, this)"),
    ),
    # CARL's Brax Ant (carl/envs/brax/carl_ant.py) on today's MJX model: a feature not in an env's
    # context keeps the model's own value (gravity -9.81 there; CARL's -9.8 is the legacy model's)
    "ant": (
        Feature("gravity", -9.81, -1000.0, -1e-6, "vertical gravitational acceleration", "m/s^2"),
        Feature("friction", 1.0, 0.0, 100.0, "sliding friction of every geom (contacts take the larger)"),
        Feature("mass_torso", 10.0, 1e-6, _INF, "torso mass, CARL's scale (relative: c/10 x the model's 0.48 kg)"),
        Feature("viscosity", 0.0, 0.0, _INF, "viscosity of the medium (MuJoCo's inertia-box fluid model)", "Pa s"),
    ),
}
FEATURES["ant-ignore-context"] = FEATURES["ant"]

# CARL features that today's MJX pipeline has no field for: brax's generalized pipeline reads them
NOT_ON_MJX = {"elasticity": "brax's generalized-pipeline restitution", "ang_damping": "brax's generalized-pipeline "
              "angular damping"}


def of(env: str) -> tuple[Feature, ...]:
    """The context features of `env`, in CARL's order; ValueError for an env without any listed."""
    try:
        return FEATURES[env]
    except KeyError:
        raise ValueError(f"no context features are listed for env {env!r}; listed: {', '.join(FEATURES)}") from None


def defaults(env: str) -> dict[str, float]:
    return {f.name: f.default for f in of(env)}


def check(env: str, names: Sequence[str]) -> tuple[str, ...]:
    """`names` as a tuple if each is a feature of `env`, listed once; else ValueError naming the bad one."""
    known = {f.name for f in of(env)}
    names = tuple(names)
    if not names:
        raise ValueError(f"{env}: no context features given; {env}'s are {', '.join(f.name for f in of(env))}")
    for n in names:
        if n not in known and n in NOT_ON_MJX and env.startswith("ant"):
            raise ValueError(f"{env}: CARL's context feature {n!r} ({NOT_ON_MJX[n]}) has no counterpart in the MJX "
                             f"model; {env}'s features: {', '.join(f.name for f in of(env))}")
        if n not in known:
            raise ValueError(f"{env} has no context feature {n!r}; its features: {', '.join(f.name for f in of(env))}")
    if len(set(names)) != len(names):
        raise ValueError(f"{env}: a context feature is named twice in {', '.join(names)}")
    return names


def parameters(env: str, names: Sequence[str], context) -> dict:
    """Every feature's value for one context: the defaults (Python floats, constants in a traced
    program, so an env reading only its paper feature traces the program it always did) with the
    features `names` taken from `context` (() for one name, (len(names),) for several)."""
    values: dict = defaults(env)
    if len(names) == 1:
        values[names[0]] = context
    else:
        for i, n in enumerate(names):
            values[n] = context[..., i]
    return values


def vector(env: str, names: Sequence[str], values: dict[str, float]) -> np.ndarray:
    """The context vector (float32, (len(names),), or () for one name) of `values` ({name: value},
    others at their default), each checked against its bounds."""
    by_name = {f.name: f for f in of(env)}
    full = {**defaults(env), **values}
    unknown = set(values) - set(by_name)
    if unknown:
        check(env, sorted(unknown))  # raises, naming the first
    for n in names:
        by_name[n].check(float(full[n]), env)
    out = np.asarray([full[n] for n in names], np.float32)
    return out[0] if len(names) == 1 else out
