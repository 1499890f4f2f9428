"""XLA compile options for this project's programs, per backend, each kept for a measured reason.

- CPU: XLA's YNNPACK fusions off (`xla_cpu_experimental_ynn_fusion_type` empty). One run's update
  is a chain of small matmuls (batch 256, 256-wide MLPs, an 8-4 encoder); with those fusions, JAX
  0.10.2's default, `python -m jcpl_jax.train --env pendulum` took 171 s twice on the 2-core
  machine, with these options 152 s and 157 s (alternating pairs).
- GPU: XLA's defaults. Command buffers around the learning loop (`WHILE`) measured slower on an
  H100 (docs/performance.md).
- GPU, by default: the programs that run once (`Trainer`: init and the evaluator) lowered with JAX's
  threefry as one kernel per call (`jax_threefry_gpu_kernel_lowering`), the others with XLA's ops
  (in the learning chunk the kernel added ~24 launches to each update and cut jcpl's update rate
  24 916 -> 19 626/s). Measured on an H200 (`tools/device_runs.sh threefry`):
  every bit the same; cold compile of jcpl's programs Pendulum 22.1 -> 16.6 s (init 4.6 -> 1.0,
  evaluator 3.4 -> 1.7), Ant 58.5 -> 48.6 s; JCPL_THREEFRY_KERNEL=off keeps XLA's ops everywhere.
  A lowering option, not an XLA one: it changes the program JAX hands XLA, and only for GPUs.

- `compile_nice` (JCPL_COMPILE_NICE): the compile threads' nice value, 0 by default, for an A/B.
- `cpu_level` (JCPL_CPU_OPT_LEVEL): XLA's CPU optimisation level (0-3) for these programs alone,
  unset by default (XLA_FLAGS' level, else XLA's 3). For processes whose programs are small and run
  briefly, as the test suite's: it compiles everything at level 0 (building, not running, is most
  of its time) and sets level 1 here where a test's programs run long enough to repay it.

An XLA that does not know an option keeps its defaults (probed once per backend), and
JCPL_XLA_DEFAULTS=1 turns every option off, for A/B measurements.
"""

from __future__ import annotations

import contextlib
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
    level = cpu_level() if backend == "cpu" else None
    return dict(_OPTIONS[backend], **({} if level is None else {"xla_backend_optimization_level": level}))


def cpu_level() -> int | None:
    """XLA's CPU optimisation level for these programs: JCPL_CPU_OPT_LEVEL (0 to 3), or None (unset:
    the process's own)."""
    value = os.environ.get("JCPL_CPU_OPT_LEVEL", "")
    if value == "":
        return None
    if value not in ("0", "1", "2", "3"):
        raise ValueError(f"JCPL_CPU_OPT_LEVEL must be an XLA optimisation level from 0 to 3, got {value!r}")
    return int(value)


def threefry_kernel() -> bool:
    """Whether one-shot programs lower JAX's threefry as one GPU kernel: yes unless
    JCPL_THREEFRY_KERNEL=off (or JCPL_XLA_DEFAULTS=1)."""
    choice = os.environ.get("JCPL_THREEFRY_KERNEL", "one-shot") or "one-shot"
    if choice not in ("one-shot", "off"):
        raise ValueError(f"JCPL_THREEFRY_KERNEL must be 'one-shot' (the default) or 'off', got {choice!r}")
    return choice == "one-shot" and os.environ.get("JCPL_XLA_DEFAULTS") != "1"


def compile_nice() -> int:
    """The nice value the compile threads take (`programs`): JCPL_COMPILE_NICE, 0 (unset) to 19.

    For an A/B of the cold grid on a GPU, where env k+1's compiles run while env k trains and
    MountainCar trained 51.0 s beside Ant's compiles against 32.9 s warm on an H100: a
    higher value leaves the host cores to the thread that launches the learning loop's kernels.
    Threads that XLA starts from its own pools keep their priority."""
    value = os.environ.get("JCPL_COMPILE_NICE", "") or "0"
    if not (value.isdigit() and int(value) <= 19):
        raise ValueError(f"JCPL_COMPILE_NICE must be a nice value from 0 to 19, got {value!r}")
    return int(value)


def lowering(one_shot: bool = False) -> contextlib.AbstractContextManager:
    """The context to trace and lower a program in: `one_shot` (a program run once) with
    threefry_kernel() lowers threefry as one kernel on GPUs (a thread-local JAX setting, so programs
    lowering in other threads keep theirs). It is in jit's cache key: jitted functions called inside
    are traced again under it, so programs that share one should agree on `one_shot`."""
    from jax._src import config as jax_config  # the setting's context manager is not public in JAX 0.10

    state = getattr(jax_config, "threefry_gpu_kernel_lowering", None)
    if one_shot and state is not None and threefry_kernel():
        return state(True)
    return contextlib.nullcontext()


def compile(jitted, *args, one_shot: bool = False):
    """`jitted.lower(*args).compile()` (or a `Traced`'s `.lower().compile()`) with this backend's
    options and `lowering(one_shot)`. (Options given to `jax.jit` itself would forbid calling the
    function inside another trace; these apply to one compile.)"""
    with lowering(one_shot):
        lowered = jitted.lower(*args)
    return lowered.compile(compiler_options=compiler_options())
