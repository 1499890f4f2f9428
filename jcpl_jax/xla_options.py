"""XLA compile options for this project's programs, per backend, each kept for a measured reason.

- CPU: XLA's YNNPACK fusions off (`xla_cpu_experimental_ynn_fusion_type` empty). One run's update
  is a chain of small matmuls (batch 256, 256-wide MLPs, an 8-4 encoder); with those fusions, JAX
  0.10.2's default, `python -m jcpl_jax.train --env pendulum` took 171 s twice on the 2-core
  machine, with these options 152 s and 157 s (alternating pairs, 2026-12-13; PERF_NOTES.md).
- GPU: XLA's defaults. Command buffers around the learning loop (`WHILE`) measured slower on an
  H100 (PERF_NOTES, fifth session).

An XLA that does not know an option keeps its defaults (probed once per backend), and
JCPL_XLA_DEFAULTS=1 turns every option off, for A/B measurements.
"""

from __future__ import annotations

import functools
import os

import jax

_OPTIONS = {"cpu": {"xla_cpu_experimental_ynn_fusion_type": ""}}


@functools.cache
def _supported(backend: str) -> bool:
    try:
        jax.jit(lambda x: x + 1, compiler_options=_OPTIONS[backend]).lower(1.0).compile()
    except Exception:  # noqa: BLE001 - an XLA without these options: its defaults
        return False
    return True


def compiler_options() -> dict | None:
    """The options for programs of JAX's default backend, or None."""
    backend = jax.default_backend()
    if os.environ.get("JCPL_XLA_DEFAULTS") == "1" or backend not in _OPTIONS or not _supported(backend):
        return None
    return dict(_OPTIONS[backend])


def compile(jitted, *args):
    """`jitted.lower(*args).compile()` with this backend's options. (Options given to `jax.jit`
    itself would forbid calling the function inside another trace; these apply to one compile.)"""
    return jitted.lower(*args).compile(compiler_options=compiler_options())
