"""Registry of contextual environments: `make("pendulum")` returns an env (see `base.ContextualEnv`);
`register` adds your own (docs/environments.md)."""

from __future__ import annotations

import dataclasses
import re
from typing import Callable

from jcpl_jax.contexts import CONTEXT_SETS, ContextSet
from jcpl_jax.envs.base import ContextualEnv, EnvState, reset_for_step, step_auto_reset


def _ant(ant_mass: str) -> ContextualEnv:
    from jcpl_jax.envs.ant import Ant  # imports brax/MJX: only when asked for

    return Ant(ant_mass)


def _ant_ignoring_context(ant_mass: str) -> ContextualEnv:
    from jcpl_jax.envs.ant import AntIgnoringContext

    return AntIgnoringContext(ant_mass)


_LOCOMOTION = {"halfcheetah": "HalfCheetah", "hopper": "Hopper", "walker2d": "Walker2d"}  # envs.locomotion


def _locomotion(name: str) -> Callable[[str], ContextualEnv]:
    def make_body(ant_mass: str) -> ContextualEnv:  # the option concerns the Ant alone
        from jcpl_jax.envs import locomotion  # imports brax/MJX: only when asked for

        return getattr(locomotion, _LOCOMOTION[name])()

    return make_body


def _classic(name: str) -> Callable[[str], ContextualEnv]:
    def make_classic(ant_mass: str) -> ContextualEnv:  # the option concerns the Ant alone
        from jcpl_jax.envs import classic

        return {"cartpole": classic.CartPole, "pendulum": classic.Pendulum,
                "mountaincar": classic.MountainCar}[name]()

    return make_classic


REGISTRY: dict[str, Callable[[str], ContextualEnv]] = {
    "cartpole": _classic("cartpole"),
    "pendulum": _classic("pendulum"),
    "mountaincar": _classic("mountaincar"),
    "ant": _ant,
    # Control for the paper's Ant: the physics ignores the torso-mass context (PAPER.md).
    "ant-ignore-context": _ant_ignoring_context,
    **{name: _locomotion(name) for name in _LOCOMOTION},
}

PAPER_ENVS = ("cartpole", "pendulum", "mountaincar", "ant")


ANT_MASS_MODES = ("relative", "absolute")  # how Ant's context sets the torso (see envs.ant)
_REGISTERED: dict[str, ContextSet] = {}  # envs added by `register`, with their context sets
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")  # an env name is a folder name in results roots


def register(name: str, factory: Callable[[], ContextualEnv], contexts: ContextSet, replace: bool = False) -> None:
    """Adds your env `name`: `factory()` builds it (a `ContextualEnv` whose `contexts` is
    `contexts`). Every command and API call of this process then takes it like a paper env
    (`RunConfig(env=name)`, `python -m jcpl_jax.train --env name` run through `train.main`, grids).
    Raises ValueError for a name that is taken (unless `replace`) or not a plain folder name, and
    for context sets that are not valid (empty, not finite, eval values inside C_train only)."""
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(f"an env name is letters, digits, '_', '.' and '-' (a folder name), got {name!r}")
    if (name in REGISTRY or name in CONTEXT_SETS) and not (replace and name in _REGISTERED):
        raise ValueError(f"environment {name!r} exists already" + (
            "; pass replace=True to register it again" if name in _REGISTERED else " (a built-in env)"))
    if not isinstance(contexts, ContextSet):
        raise ValueError(f"contexts must be a jcpl_jax.contexts.ContextSet, got {type(contexts).__name__}")
    if contexts.env != name:
        raise ValueError(f"contexts.env is {contexts.env!r}, not the name it is registered under, {name!r}")
    contexts.validate(contexts.train, "C_train")
    contexts.validate(contexts.eval, "C_eval")
    contexts.validate([contexts.default], "default context")
    if not callable(factory):
        raise ValueError(f"factory must be callable (it builds the env), got {factory!r}")

    def make_registered(ant_mass: str) -> ContextualEnv:  # the option concerns the Ant alone
        env = factory()
        if getattr(env, "contexts", None) != contexts:
            raise ValueError(f"the env that {name!r}'s factory builds has other context sets than were registered")
        return env

    REGISTRY[name] = make_registered
    _REGISTERED[name] = contexts


def registered(name: str) -> bool:
    """Whether `name` was added by `register` (not a built-in env)."""
    return name in _REGISTERED


def make(name: str, ant_mass: str = "relative", contexts: ContextSet | None = None) -> ContextualEnv:
    """The env called `name`; an unknown name or option raises ValueError listing the valid ones.

    `ant_mass` (Ant only): `relative`, the torso at (c / 10) x the model's own, or `absolute`, c kg.
    `contexts` (a built-in env's `features.context_set`): the env varies that set's feature instead
    of the paper's.
    """
    try:
        factory = REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown environment {name!r}; valid names: {', '.join(REGISTRY)}") from None
    if ant_mass not in ANT_MASS_MODES:
        raise ValueError(f"unknown --ant-mass {ant_mass!r}; valid: {', '.join(ANT_MASS_MODES)}")
    env = factory(ant_mass)
    if contexts is None or contexts == env.contexts:
        return env
    if name in _REGISTERED:
        raise ValueError(f"{name} is a registered env: its contexts are the ones registered")
    if dataclasses.is_dataclass(env):  # the classic envs
        return dataclasses.replace(env, context_features=contexts.features, contexts=contexts)
    return type(env)(ant_mass, context_features=contexts.features, contexts=contexts)


def contexts_for(config) -> ContextSet:
    """The context sets a `RunConfig` trains and evaluates on: its env's paper set, or those of
    `config.context_features` (`features.context_set`, with `train_contexts` / `eval_contexts`)."""
    from jcpl_jax.envs import features

    if not (config.context_features or config.train_contexts or config.eval_contexts):
        return contexts_of(config.env)
    if config.env in _REGISTERED:
        raise ValueError(f"{config.env} is a registered env: its contexts are the ones registered, not "
                         f"--context-features / --train-contexts / --eval-contexts")
    contexts_of(config.env)  # an unknown env named as such
    # `--context-features g l` and `g,l` alike
    names = tuple(n for item in config.context_features for n in item.split(",") if n)
    return features.context_sets(config.env, names or (contexts_of(config.env).feature,), config.train_contexts,
                                 config.eval_contexts)


def contexts_of(name: str):
    """The paper's context sets of env `name`, without building the env (Ant loads brax)."""
    from jcpl_jax.contexts import context_set

    if name not in REGISTRY:
        raise ValueError(f"unknown environment {name!r}; valid names: {', '.join(REGISTRY)}")
    if name in _REGISTERED:
        return _REGISTERED[name]
    if name in _LOCOMOTION:
        from jcpl_jax.envs import features

        return features.context_set(name, features.WALKER_FEATURE)
    return context_set("ant" if name == "ant-ignore-context" else name)


def from_config(config) -> ContextualEnv:
    """The env of a `RunConfig`, with its env options and context sets."""
    return make(config.env, ant_mass=config.ant_mass, contexts=contexts_for(config))


__all__ = ["ANT_MASS_MODES", "ContextualEnv", "EnvState", "PAPER_ENVS", "REGISTRY", "contexts_for", "contexts_of",
           "from_config", "make", "register", "registered", "reset_for_step", "step_auto_reset"]
