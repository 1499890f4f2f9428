"""Registry of contextual environments: `make("pendulum")` returns an env (see `base.ContextualEnv`)."""

from __future__ import annotations

from typing import Callable

from jcpl_jax.envs.base import ContextualEnv, EnvState, reset_for_step, step_auto_reset


def _ant(ant_mass: str) -> ContextualEnv:
    from jcpl_jax.envs.ant import Ant  # imports brax/MJX: only when asked for

    return Ant(ant_mass)


def _ant_ignoring_context(ant_mass: str) -> ContextualEnv:
    from jcpl_jax.envs.ant import AntIgnoringContext

    return AntIgnoringContext(ant_mass)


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
}

PAPER_ENVS = ("cartpole", "pendulum", "mountaincar", "ant")


ANT_MASS_MODES = ("relative", "absolute")  # how Ant's context sets the torso (see envs.ant)


def make(name: str, ant_mass: str = "relative") -> ContextualEnv:
    """The env called `name`; an unknown name or option raises ValueError listing the valid ones.

    `ant_mass` (Ant only): `relative`, the torso at (c / 10) x the model's own, or `absolute`, c kg.
    """
    try:
        factory = REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown environment {name!r}; valid names: {', '.join(REGISTRY)}") from None
    if ant_mass not in ANT_MASS_MODES:
        raise ValueError(f"unknown --ant-mass {ant_mass!r}; valid: {', '.join(ANT_MASS_MODES)}")
    return factory(ant_mass)


def contexts_of(name: str):
    """The paper's context sets of env `name`, without building the env (Ant loads brax)."""
    from jcpl_jax.contexts import context_set

    if name not in REGISTRY:
        raise ValueError(f"unknown environment {name!r}; valid names: {', '.join(REGISTRY)}")
    return context_set("ant" if name == "ant-ignore-context" else name)


def from_config(config) -> ContextualEnv:
    """The env of a `RunConfig`, with its env options."""
    return make(config.env, ant_mass=config.ant_mass)


__all__ = ["ANT_MASS_MODES", "ContextualEnv", "EnvState", "PAPER_ENVS", "REGISTRY", "contexts_of", "from_config",
           "make", "reset_for_step", "step_auto_reset"]
