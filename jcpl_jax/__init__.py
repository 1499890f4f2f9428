"""jcpl_jax: joint context and policy learning for zero-shot generalisation in contextual RL, in JAX.

    import jcpl_jax
    result = jcpl_jax.train_sweep(jcpl_jax.RunConfig(env="pendulum"), methods=["hidden", "jcpl"], seeds=[0, 1])
    policy = jcpl_jax.load_policy("runs/pendulum-jcpl-seed0", method="jcpl", seed=0)

The names below are imported on first use (JAX and flax load only when something needs them).
"""

import importlib

__version__ = "0.3.0"

_EXPORTS = {
    "train_sweep": "jcpl_jax.api", "load_policy": "jcpl_jax.api", "evaluate_sweep": "jcpl_jax.api",
    "evaluate_interventions": "jcpl_jax.api",
    "reproduce_grid": "jcpl_jax.api", "Policy": "jcpl_jax.api", "Episode": "jcpl_jax.api",
    "SweepResult": "jcpl_jax.running.sweep",
    "RunConfig": "jcpl_jax.config", "SACConfig": "jcpl_jax.config", "EncoderConfig": "jcpl_jax.config",
}
__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    try:  # a submodule: jcpl_jax.envs, jcpl_jax.rendering, ...
        return importlib.import_module(f"{__name__}.{name}")
    except ModuleNotFoundError:
        raise AttributeError(f"module 'jcpl_jax' has no attribute {name!r}") from None
