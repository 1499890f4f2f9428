"""CARL's context features of each env: names, defaults and bounds, as data.

A feature is a physical parameter an env can read from its context instead of using its default.
The names, defaults and bounds are CARL's (`carl/envs/gymnasium/classic_control/carl_*.py`); the
bounds are inclusive, as CARL's `UniformFloatContextFeature` samples them. An env built with
`context_features=("g", "l")` reads a (2,) context vector in that order and every other feature at
its default; with one feature its context is a () scalar, as the paper's envs have it.

    features.of("pendulum")            # the env's features, in CARL's order
    features.defaults("pendulum")      # {name: default}
    features.check("pendulum", ("g", "l"))   # the names as a tuple, or ValueError naming the bad one
    features.context_set("pendulum", "g")    # C_train and C_eval for g by the rule below
    features.context_grid("pendulum", ("g", "l"))   # both at once: the grid of their sets

Context sets for any feature (`context_set`): C_train = default x 2^(-1.5, -0.5, 0.5, 1.5) and
C_eval = default x 2^(-3, -2, -1, 0, 1, 2, 3), so C_eval holds the default, three interpolation
values (|exponent| <= 1) and four extrapolation values, disjoint from C_train; values outside the
feature's bounds are dropped. Either set can be given instead (`--train-contexts`,
`--eval-contexts`); a feature whose default is 0 has no multiples and needs both.

Several features at once (`context_grid`, `--context-features g l`): C_train and C_eval are the
grids of each feature's sets (Pendulum's g and l: 4 x 5 training and 7 x 10 eval contexts), a
context is interpolation when every feature lies within C_train's range, and the given sets are
flat lists of d values per context.
"""

from __future__ import annotations

import dataclasses
import itertools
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

# the MJX bodies' shared physics (envs.mjx), at the models' own values
_GRAVITY = Feature("gravity", -9.81, -1000.0, -1e-6, "vertical gravitational acceleration", "m/s^2")
_VISCOSITY = Feature("viscosity", 0.0, 0.0, _INF, "viscosity of the medium (MuJoCo's inertia-box fluid model)", "Pa s")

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
        _GRAVITY,
        Feature("friction", 1.0, 0.0, 100.0, "sliding friction of every geom (the model's: 1; contacts take the larger)"),
        Feature("mass_torso", 10.0, 1e-6, _INF, "torso mass, CARL's scale (relative: c/10 x the model's 0.48 kg)"),
        _VISCOSITY,
    ),
}
FEATURES["ant-ignore-context"] = FEATURES["ant"]


WALKER_FEATURE = "mass_torso"  # HalfCheetah's, Hopper's and Walker2d's default context feature


def _locomotion(masses: dict[str, float]) -> tuple[Feature, ...]:
    """CARL's features of its brax walkers (carl/envs/brax/carl_<env>.py) on today's MJX models:
    gravity at the model's -9.81, friction relative to the model's own (envs.mjx), the torso's mass
    on CARL's scale (default 10, relative to the model's torso), and every other body's mass
    (default the model's, in kg)."""
    return (
        _GRAVITY,
        Feature("friction", 1.0, 0.0, 100.0, "sliding friction of every geom, times the model's own"),
        _VISCOSITY,
        Feature(WALKER_FEATURE, 10.0, 1e-6, _INF, "torso mass, CARL's scale (relative: c/10 x the model's torso)"),
        *(Feature(f"mass_{body}", kg, 1e-6, _INF, f"{body.replace('_', ' ')} mass", "kg") for body, kg in masses.items()),
    )


# CARL's defaults for the bodies other than the torso: the models' masses (kg)
FEATURES["halfcheetah"] = _locomotion({"bthigh": 1.5435146, "bshin": 1.5874476, "bfoot": 1.0953975,
                                       "fthigh": 1.4380753, "fshin": 1.2008368, "ffoot": 0.8845188})
FEATURES["hopper"] = _locomotion({"thigh": 4.0578904, "leg": 2.7813568, "foot": 5.3155746})
FEATURES["walker2d"] = _locomotion({"thigh": 4.0578904, "leg": 2.7813568, "foot": 3.1667254,
                                    "thigh_left": 4.0578904, "leg_left": 2.7813568, "foot_left": 3.1667254})
MJX_BODIES = ("ant", "ant-ignore-context", "halfcheetah", "hopper", "walker2d")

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
        if n not in known and n in NOT_ON_MJX and env in MJX_BODIES:
            raise ValueError(f"{env}: CARL's context feature {n!r} ({NOT_ON_MJX[n]}) has no counterpart in the MJX "
                             f"model; {env}'s features: {', '.join(f.name for f in of(env))}")
        if n not in known:
            raise ValueError(f"{env} has no context feature {n!r}; its features: {', '.join(f.name for f in of(env))}")
    if len(set(names)) != len(names):
        raise ValueError(f"{env}: a context feature is named twice in {', '.join(names)}")
    return names


def selected(names: Sequence[str], context) -> dict:
    """{name: value} of the features `names` in `context` (() for one name, (len(names),) for several)."""
    return {names[0]: context} if len(names) == 1 else {n: context[..., i] for i, n in enumerate(names)}


def parameters(env: str, names: Sequence[str], context) -> dict:
    """Every feature's value for one context: the defaults (Python floats, constants in a traced
    program, so an env reading only its paper feature traces the program it always did) with the
    features `names` taken from `context`."""
    return {**defaults(env), **selected(names, context)}


TRAIN_EXPONENTS = (-1.5, -0.5, 0.5, 1.5)  # C_train = default x 2^e
EVAL_EXPONENTS = (-3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0)  # C_eval = default x 2^e


def context_set(env: str, feature: str, train: Sequence[float] = (), eval: Sequence[float] = ()):
    """The `contexts.ContextSet` of `env` varying `feature`: the paper's set where `feature` is the
    paper's and neither set is given, else the module's rule (each set replaced where given).
    ValueError names a value out of the feature's bounds, or a rule that leaves fewer than two values."""
    from jcpl_jax.contexts import CONTEXT_SETS, ContextSet

    (name,) = check(env, (feature,))
    f = {x.name: x for x in of(env)}[name]
    paper = CONTEXT_SETS.get("ant" if env == "ant-ignore-context" else env)
    if paper is not None and paper.feature == name:
        if not train and not eval:
            return paper
        rule_train, rule_eval = paper.train, paper.eval
    elif f.default == 0:
        if not (train and eval):
            raise ValueError(f"{env}: context feature '{name}' defaults to 0, so it has no multiples to build "
                             f"context sets from: give both --train-contexts and --eval-contexts")
        rule_train = rule_eval = ()
    else:
        # four significant digits (the values a user would type), ascending
        inside = lambda vs: tuple(sorted(float(f"{v:.4g}") for v in vs if f.lower <= v <= f.upper))
        rule_train = inside(f.default * 2.0 ** e for e in TRAIN_EXPONENTS)
        rule_eval = inside(f.default * 2.0 ** e for e in EVAL_EXPONENTS)
    sets = {}
    for what, given, rule in (("C_train", train, rule_train), ("C_eval", eval, rule_eval)):
        values = tuple(float(v) for v in given) or rule
        for v in values:
            f.check(v, env)
        if len(values) < 2 and not given:
            raise ValueError(f"{env}: the rule leaves {len(values)} {what} value(s) of '{name}' inside its bounds "
                             f"[{f.lower}, {f.upper}]: give them with --{'train' if what == 'C_train' else 'eval'}"
                             f"-contexts")
        sets[what] = values
    below, above = np.nextafter(f.lower, -np.inf), np.nextafter(f.upper, np.inf)  # ContextSet's bounds are open
    return ContextSet(env=env, feature=name, description=f.description, unit=f.unit, default=f.default,
                      train=sets["C_train"], eval=sets["C_eval"], lower=float(below), upper=float(above))


def context_grid(env: str, names: Sequence[str], train: Sequence[float] = (), eval: Sequence[float] = ()):
    """The `contexts.ContextSet` of `env` varying the features `names` (two or more) at once:
    C_train and C_eval are the grids (row-major, the first feature slowest) of each feature's own
    sets by `context_set`'s rule, so the interpolation region is C_train's box; `train` / `eval`
    given replace a grid with their vectors, a flat list of d values per context. ValueError names a
    value out of its feature's bounds, or a list whose length is not a multiple of d."""
    from jcpl_jax.contexts import ContextSet

    names = check(env, names)
    d = len(names)
    by_name = {f.name: f for f in of(env)}
    sets = [] if train and eval else [context_set(env, n) for n in names]  # each feature's rule (or paper) sets
    grids = {}
    for what, given, rule in (("C_train", train, lambda cs: cs.train), ("C_eval", eval, lambda cs: cs.eval)):
        if given:
            if len(given) % d:
                raise ValueError(f"{env}: --{'train' if what == 'C_train' else 'eval'}-contexts lists {len(given)} "
                                 f"values for {d} features ({', '.join(names)}): give {d} per context")
            rows = [tuple(float(v) for v in given[i:i + d]) for i in range(0, len(given), d)]
            for row in rows:
                for n, v in zip(names, row):
                    by_name[n].check(v, env)
        else:
            rows = [tuple(float(v) for v in row) for row in itertools.product(*(rule(cs) for cs in sets))]
        grids[what] = tuple(rows)
    feats = [by_name[n] for n in names]
    open_bounds = lambda x, to: float(np.nextafter(x, to))  # ContextSet's bounds are open
    return ContextSet(env=env, feature=",".join(names), description="; ".join(f.description for f in feats),
                      unit="; ".join(f.unit for f in feats), default=tuple(f.default for f in feats),
                      train=grids["C_train"], eval=grids["C_eval"],
                      lower=tuple(open_bounds(f.lower, -np.inf) for f in feats),
                      upper=tuple(open_bounds(f.upper, np.inf) for f in feats))


def context_sets(env: str, names: Sequence[str], train: Sequence[float] = (), eval: Sequence[float] = ()):
    """The context sets of `env` varying `names`: `context_set` for one feature, `context_grid` for several."""
    if len(names) > 1:
        return context_grid(env, names, train, eval)
    return context_set(env, names[0], train, eval)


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
