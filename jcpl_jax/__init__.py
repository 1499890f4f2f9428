"""jcpl_jax: joint context and policy learning for zero-shot generalisation in contextual RL, in JAX."""

__version__ = "0.1.0"
