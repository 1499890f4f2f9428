"""Registry of contextual environments: `make("pendulum")` returns an env (see `base.ContextualEnv`)."""

from __future__ import annotations

from typing import Callable

from jcpl_jax.envs.base import ContextualEnv, EnvState, step_auto_reset


def _ant() -> ContextualEnv:
    from jcpl_jax.envs.ant import Ant  # imports brax/MJX: only when asked for

    return Ant()


def _ant_ignoring_context() -> ContextualEnv:
    from jcpl_jax.envs.ant import AntIgnoringContext

    return AntIgnoringContext()


def _classic(name: str) -> Callable[[], ContextualEnv]:
    def make_classic() -> ContextualEnv:
        from jcpl_jax.envs import classic

        return {"cartpole": classic.CartPole, "pendulum": classic.Pendulum,
                "mountaincar": classic.MountainCar}[name]()

    return make_classic


REGISTRY: dict[str, Callable[[], ContextualEnv]] = {
    "cartpole": _classic("cartpole"),
    "pendulum": _classic("pendulum"),
    "mountaincar": _classic("mountaincar"),
    "ant": _ant,
    # Control for the paper's Ant: the physics ignores the torso-mass context (PAPER.md).
    "ant-ignore-context": _ant_ignoring_context,
}

PAPER_ENVS = ("cartpole", "pendulum", "mountaincar", "ant")


def make(name: str) -> ContextualEnv:
    """The env called `name`; an unknown name raises ValueError listing the valid ones."""
    try:
        factory = REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown environment {name!r}; valid names: {', '.join(REGISTRY)}") from None
    return factory()


__all__ = ["ContextualEnv", "EnvState", "PAPER_ENVS", "REGISTRY", "make", "step_auto_reset"]
