"""Seconds to trace and compile each program of a sweep, as `python -m jcpl_jax.reproduce` builds them.

    python tools/compile_times.py --envs pendulum ant --methods hidden explicit predictive jcpl default

Per env: the traced-method trainer of the paper's grid (one program for every method) and, for
comparison, a trainer specialised to the first method alone; for each, lower + compile seconds of
`init`, `warmup`, `learn_chunk` and the evaluator, after the seconds to trace the env step that
warm-up and learning share (`Trainer._trace_env_step`, which `start_compiling` runs first; before
2026-12-18 the warm-up's figure held it). No compilation cache is read or written
(`jax_compilation_cache_dir` is left unset), so every figure is a cold compile. Prints a table.

`--phases` also records each compile in JAX's profiler and prints where XLA spent it: the summed
seconds of its named trace events (HLO passes such as `priority-fusion`, GEMM autotuning, LLVM IR
emission, `PTX->CUBIN`), nested events inside their parents and per-module code generation summed
over XLA's threads, so the rows overlap. `--gpu h100` compiles for that GPU without one, as
`hlo_ops.py --gpu` does (no autotuning then: XLA has no device to time GEMMs on).
JCPL_THREEFRY_KERNEL=one-shot compiles as the product then does (`xla_options.lowering`).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import glob
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jcpl_jax.config import RunConfig  # noqa: E402
from jcpl_jax.algorithm import evaluation  # noqa: E402
from jcpl_jax.running import sweep as sweep_lib  # noqa: E402
from jcpl_jax.running import programs, xla_options  # noqa: E402


def _xla_only() -> jax.profiler.ProfileOptions:
    options = jax.profiler.ProfileOptions()
    options.python_tracer_level = 0  # Python's frames recorded would slow tracing several-fold
    return options


_XLA_ONLY = _xla_only()


class Compiler:
    """Compiles programs as the product does and keeps the seconds, and with `phases` XLA's own
    trace events of each compile (seconds summed by event name); with `sharding` for a GPU, deviceless."""

    def __init__(self, phases: bool = False, sharding: jax.sharding.Sharding | None = None):
        self.phases: collections.Counter | None = collections.Counter() if phases else None
        self.sharding = sharding  # a described GPU's device (hlo_ops.gpu_sharding), or None: this backend

    def __call__(self, fn, *args, one_shot: bool = False) -> float:
        """Lower + compile seconds of `fn(*args)`; `one_shot` as `xla_options.lowering` has it
        (`Trainer`: init and the evaluator)."""
        if self.sharding is not None:
            from hlo_ops import placed  # tools/ is on sys.path when run as a script

            args = placed(args, self.sharding)
        options = None if self.sharding is not None else xla_options.compiler_options()  # a GPU's: XLA's defaults
        with tempfile.TemporaryDirectory() as trace:
            with jax.profiler.trace(trace, profiler_options=_XLA_ONLY) if self.phases is not None else contextlib.nullcontext():
                t0 = time.perf_counter()  # lower + compile, as the product waits for them
                with xla_options.lowering(one_shot):
                    lowered = fn.lower(*args)
                lowered.compile(compiler_options=options)
                seconds = time.perf_counter() - t0
            if self.phases is not None:
                self.phases.update(xla_events(trace))
        return seconds


def xla_events(trace_dir: str) -> collections.Counter:
    """Seconds per event name in a profiler trace, XLA's events only (not Python frames or the
    thread pool's bookkeeping)."""
    seconds = collections.Counter()
    for path in glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True):
        for plane in jax.profiler.ProfileData.from_file(path).planes:
            for line in plane.lines:
                for event in line.events:
                    if not event.name.startswith(("$", "ThreadpoolListener")):
                        seconds[event.name] += event.duration_ns / 1e9
    return seconds


def program_times(config: RunConfig, labels: list[str], seeds: int, static: bool, compile_: Compiler) -> dict:
    method = sweep_lib.specialised(sweep_lib.make_sweep(config, labels[:1], [0])) if static else None
    trainer = programs.Trainer(config, static_method=method)
    sweep = sweep_lib.for_trainer(config, labels[:1] if static else labels, list(range(seeds)), trainer)
    inputs = sweep_lib.init_inputs(trainer, sweep)
    state = trainer.abstract_state(inputs)
    t0 = time.perf_counter()  # as `start_compiling` does first: the env step that warm-up and learning call
    trainer._trace_env_step(state)  # tracing is the same for every backend
    times = {"env_step": time.perf_counter() - t0, "init": compile_(trainer.init, *inputs, one_shot=True)}
    times["warmup"] = compile_(trainer.warmup, state)
    times["learn_chunk"] = compile_(trainer.learn_chunk, state, jnp.int32(0), jnp.int32(0))
    evaluator = jax.jit(evaluation.make_evaluator(trainer.env, trainer.agent, config.eval_episodes,
                                                  config.encoder.context_list_size,
                                                  static_method=trainer.static_method, runs_axis=trainer.runs))
    contexts = jnp.asarray(trainer.contexts.eval, jnp.float32)
    rows = sweep.runs + sweep.padding
    keys = jax.ShapeDtypeStruct((rows, 2), jnp.uint32)
    random = jax.ShapeDtypeStruct((rows,), jnp.bool_)  # rows that act at random (the reference)
    times["evaluate"] = compile_(evaluator, state.agent.params, state.method, contexts, keys, random, one_shot=True)
    return times


def print_phases(title: str, phases: collections.Counter, total_s: float, most: int = 24) -> None:
    print(f"\nwhere XLA spent {title}'s compiles ({total_s:.1f} s of wall; rows overlap):")
    print("| XLA trace event | seconds, summed | share of the wall |\n| --- | ---: | ---: |")
    for name, seconds in phases.most_common(most):
        print(f"| {name[:80]} | {seconds:.1f} | {seconds / total_s:.0%} |")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["pendulum", "ant"])
    p.add_argument("--methods", nargs="+", default=["hidden", "explicit", "predictive", "jcpl", "default"])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--sets", nargs="+", choices=["traced", "specialised"], default=["traced", "specialised"],
                   help="which program sets to compile")
    p.add_argument("--full-reset", action="store_true",
                   help="Ant's auto-reset runs brax's whole reset, as before Ant.reset_for_step (an A/B of that change)")
    p.add_argument("--phases", action="store_true", help="where XLA spent each env's compiles (its trace events)")
    p.add_argument("--gpu", default=None, help="compile for this GPU without one (tools/gpu_targets/)")
    args = p.parse_args(argv)
    sharding = None
    if args.gpu:  # the host traces; the CUDA plugin only compiles
        jax.config.update("jax_platforms", "cpu")
        from hlo_ops import gpu_sharding  # tools/ is on sys.path when run as a script

        sharding = gpu_sharding(args.gpu)
    if args.full_reset:
        from jcpl_jax.envs import ant

        ant.Ant.reset_for_step = ant.Ant.reset
    device = f"deviceless {args.gpu}" if args.gpu else getattr(jax.devices()[0], "device_kind", jax.devices()[0])
    print(f"# {device} ({jax.default_backend()}), jax {jax.__version__}, "
          f"{time.strftime('%Y-%m-%d')}{', full reset' if args.full_reset else ''}"
          f"{', threefry kernel in init and the evaluator' if xla_options.threefry_kernel() else ''}", flush=True)
    rows = []
    for env in args.envs:
        config = RunConfig(env=env)
        for static in [s == "specialised" for s in args.sets]:
            compiler = Compiler(args.phases, sharding)
            t = program_times(config, args.methods, args.seeds, static, compiler)
            what = args.methods[0] + " alone" if static else f"{len(args.methods)} methods traced"
            rows.append((env, what, t))
            print(env, what, {k: round(v, 1) for k, v in t.items()}, flush=True)
            if compiler.phases is not None:
                print_phases(f"{env}, {what}", compiler.phases, sum(t.values()))
    print("\n| env | program set | env step traced | init | warmup | learn_chunk | evaluate | total (s) |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for env, what, t in rows:
        print(f"| {env} | {what} | " + " | ".join(f"{t[k]:.1f}" for k in ("env_step", "init", "warmup", "learn_chunk", "evaluate"))
              + f" | {sum(t.values()):.1f} |")
    return 0


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    sys.exit(main())
