"""The paper's context sets (Table 5) and the interpolation/extrapolation split.

Each environment varies one context feature, named as CARL names it. Values are in the feature's
physical unit, exactly as the paper's table lists them:

| env         | feature      | default | C_train                              | C_eval                 |
| ----------- | ------------ | ------- | ------------------------------------ | ---------------------- |
| cartpole    | `tau` (s)    | 0.02    | 0.007 0.012 0.021 0.034 0.057        | 0.002 ... 0.200 (10)   |
| pendulum    | `l` (m)      | 1.0     | 0.07 0.16 0.34 0.73 1.58             | 0.01 ... 10.0 (10)     |
| mountaincar | `power`      | 0.0015  | -5 -3 -1 1 3 5                       | -10 -8 ... 8 10 (11)   |
| ant         | `mass_torso` | 10 (kg) | 25 35 45 55 65 75                    | 1 10 20 ... 100 (11)   |

MountainCar's `power` values are raw, thousands of times CARL's default 0.0015 (the authors'
configs give `train_values: [-5, -3, -1, 1, 3, 5]`): the velocity clip (0.07 per step) then
dominates, negative power reverses the action and 0 leaves the car unpowered.

Ant's `mass_torso` is on CARL's scale (default 10 kg, the legacy Brax Ant's torso). By default
(`--ant-mass relative`) the MJX model's torso (0.48 kg) is scaled by c / 10, inertia and derived
constants alike; `--ant-mass absolute` sets c kilograms literally (see `jcpl_jax.envs.ant`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np


@dataclasses.dataclass(frozen=True)
class ContextSet:
    """One environment's context feature and the paper's train/eval values for it.

    Several features at once (`envs.features.context_grid`): `feature` names them joined by commas
    ("g,l"), `description` and `unit` likewise by "; ", and `default`, each value of `train` and
    `eval`, `lower` and `upper` are tuples with one entry per feature, in that order: a context is
    then a (d,) vector (`dim` d), where one feature's is a () scalar (`dim` 0).
    """

    env: str
    feature: str  # CARL's name of the varied feature (several: "g,l")
    description: str  # what it is, for plots and messages
    unit: str  # physical unit ("" if dimensionless)
    default: float | tuple[float, ...]  # CARL's default value: the `default` agent trains here
    train: tuple  # C_train: floats, or (d,) tuples
    eval: tuple  # C_eval, disjoint from C_train
    lower: float | tuple[float, ...] = -math.inf  # physical range: values must be > lower (exclusive) ...
    upper: float | tuple[float, ...] = math.inf  # ... and < upper

    @property
    def features(self) -> tuple[str, ...]:
        return tuple(self.feature.split(","))

    @property
    def dim(self) -> int:
        """0 for one feature (a context is a scalar), d for d features (a (d,) vector)."""
        return 0 if np.ndim(self.default) == 0 else len(self.default)

    @property
    def shape(self) -> tuple[int, ...]:
        """A context's shape: () or (d,)."""
        return (self.dim,) if self.dim else ()

    @property
    def label(self) -> str:
        """Axis label, e.g. "l: pole length (m)"."""
        unit = f" ({self.unit})" if self.unit else ""
        return f"{self.feature}: {self.description}{unit}"

    def validate(self, values: Sequence, what: str = "context set") -> np.ndarray:
        """Returns `values` as a float32 array ((n,) or (n, d)), or raises ValueError naming env,
        feature and value."""
        arr = np.asarray(values, dtype=np.float64).reshape((-1,) + self.shape)
        if arr.size == 0:
            raise ValueError(f"{self.env}: the {what} of context feature '{self.feature}' is empty")
        columns = arr.reshape(len(arr), -1).T
        for name, description, lower, upper, column in zip(
                self.features, self.description.split("; "), np.broadcast_to(self.lower, len(columns)),
                np.broadcast_to(self.upper, len(columns)), columns):
            for v in column:
                if not np.isfinite(v):
                    raise ValueError(f"{self.env}: context feature '{name}' ({description}) "
                                     f"must be finite, got {v} in the {what}")
                if not (lower < v < upper):
                    raise ValueError(f"{self.env}: context feature '{name}' ({description}) must lie in "
                                     f"({lower}, {upper}), got {v} in the {what}")
        return arr.astype(np.float32)


def format_context(value) -> str:
    """A context for tables, ticks and messages: "0.5" for a scalar, "(5, 0.5)" for a vector."""
    v = np.asarray(value, np.float64)
    return f"{float(v):g}" if v.ndim == 0 else "(" + ", ".join(f"{x:g}" for x in v) + ")"


CONTEXT_SETS: dict[str, ContextSet] = {
    "cartpole": ContextSet(
        env="cartpole",
        feature="tau",
        description="integration time step",
        unit="s",
        default=0.02,
        train=(0.007, 0.012, 0.021, 0.034, 0.057),
        eval=(0.002, 0.003, 0.006, 0.009, 0.015, 0.026, 0.043, 0.072, 0.120, 0.200),
        lower=0.0,
    ),
    "pendulum": ContextSet(
        env="pendulum",
        feature="l",
        description="pole length",
        unit="m",
        default=1.0,
        train=(0.07, 0.16, 0.34, 0.73, 1.58),
        eval=(0.01, 0.02, 0.05, 0.1, 0.22, 0.46, 1.0, 2.15, 4.64, 10.00),
        lower=0.0,
    ),
    "mountaincar": ContextSet(
        env="mountaincar",
        feature="power",
        description="engine power (raw, CARL default 0.0015)",
        unit="",
        default=0.0015,
        train=(-5.0, -3.0, -1.0, 1.0, 3.0, 5.0),
        eval=(-10.0, -8.0, -6.0, -4.0, -2.0, 0.0, 2.0, 4.0, 6.0, 8.0, 10.0),
    ),
    "ant": ContextSet(
        env="ant",
        feature="mass_torso",
        description="torso mass, CARL's scale (relative: c/10 x the model's 0.48 kg)",
        unit="",
        default=10.0,
        train=(25.0, 35.0, 45.0, 55.0, 65.0, 75.0),
        eval=(1.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0, 100.0),
        lower=0.0,
    ),
}


def context_set(env: str) -> ContextSet:
    """The paper's context set of `env`; unknown names raise ValueError listing the known ones."""
    try:
        return CONTEXT_SETS[env]
    except KeyError:
        raise ValueError(
            f"unknown environment {env!r}; known: {', '.join(sorted(CONTEXT_SETS))}"
        ) from None


def interpolation_mask(eval_values: Sequence, train_values: Sequence) -> np.ndarray:
    """Boolean mask over `eval_values`: True where min(C_train) <= c <= max(C_train); for vector
    contexts ((n, d) values) in every feature: inside C_train's bounding box.

    True marks the *interpolation* subset, False the *extrapolation* subset (paper, Sec. 4).
    """
    tr = np.asarray(train_values, dtype=np.float64)
    if tr.size == 0:
        raise ValueError("the train context set is empty: interpolation is undefined")
    tr = tr.reshape(-1, tr.shape[-1] if tr.ndim == 2 else 1)  # (K, 1) or (K, d)
    ev = np.asarray(eval_values, dtype=np.float64).reshape(-1, tr.shape[1])
    return np.all((ev >= tr.min(0)) & (ev <= tr.max(0)), -1)


def split(eval_values: Sequence[float], train_values: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """(interpolation values, extrapolation values) of C_eval relative to C_train."""
    ev = np.asarray(eval_values, dtype=np.float32).reshape(-1)
    mask = interpolation_mask(ev, train_values)
    return ev[mask], ev[~mask]
