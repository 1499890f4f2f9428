"""What every command line shares: exit statuses, the launch flags (several processes, the
compilation cache, TensorBoard), and turning the API's exceptions into one line and a status.

Exit statuses: 0 done, 1 failed (a write, an unexpected error), 2 bad input, 3 NaN/Inf in
training, 4 Q diverged with --stop-on-divergence, 128 + signal when interrupted.
"""

from __future__ import annotations

import argparse
import functools
import gc
import os
import sys

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_NONFINITE, EXIT_DIVERGED = 0, 1, 2, 3, 4


def default_cache_dir() -> str:
    """The persistent XLA compilation cache: $JCPL_COMPILE_CACHE, else the user's cache folder."""
    if os.environ.get("JCPL_COMPILE_CACHE"):
        return os.environ["JCPL_COMPILE_CACHE"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jcpl_jax", "xla")


def add_launch_arguments(parser: argparse.ArgumentParser) -> None:
    """--distributed and its launch settings, the compilation cache."""
    group = parser.add_argument_group("launch", "several processes, compilation cache")
    group.add_argument("--distributed", action="store_true",
                       help="join a job of several processes (jax.distributed) and spread the runs over every "
                            "process's devices; start the same command in each (see --coordinator)")
    group.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                       help="with --distributed: process 0's address (default: $JAX_COORDINATOR_ADDRESS, "
                            "else SLURM / Open MPI auto-detection)")
    group.add_argument("--num-processes", type=int, default=None, metavar="N",
                       help="with --distributed: processes in the job (default: $JAX_NUM_PROCESSES)")
    group.add_argument("--process-id", type=int, default=None, metavar="I",
                       help="with --distributed: this process's index, 0..N-1 (default: $JAX_PROCESS_ID)")
    group.add_argument("--compile-cache", default=default_cache_dir(), metavar="DIR",
                       help="persistent XLA compilation cache, and in its programs/ folder the compiled "
                            "programs themselves (a run that builds a program an earlier one built loads it "
                            "without tracing it) (default: %(default)s)")
    group.add_argument("--no-compile-cache", action="store_true",
                       help="trace and compile every program afresh (neither cache)")


@functools.cache
def tune_gc() -> None:
    """Python's garbage collector for a command's process: what exists by now (the imports) is
    frozen, never scanned again, and a young-generation collection comes every 10 000 net
    allocations instead of 700. Tracing and lowering a program allocate millions of short-lived
    objects: at the defaults the collector took ~3 s of the ~15-18 s of CPU that tracing and
    lowering six tiny Pendulum sweeps' programs took, with both ~0.4 s (2-core CPU). Once per
    process, as frozen objects are never freed."""
    gc.collect()
    gc.freeze()
    gc.set_threshold(10_000, *gc.get_threshold()[1:])


def launch(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    """Joins the job (before anything asks JAX for its devices) and turns the cache on; a bad
    launch setting is a one-line parser error."""
    import jax

    from jcpl_jax.running import parallel, program_cache, xla_options

    from jcpl_jax import files

    tune_gc()

    try:
        # a bad JCPL_THREEFRY_KERNEL, JCPL_COMPILE_NICE, JCPL_CPU_OPT_LEVEL or JCPL_PEER_TIMEOUT_S,
        # named before anything runs
        xla_options.threefry_kernel()
        xla_options.compile_nice()
        xla_options.cpu_level()
        parallel.peer_timeout()
    except ValueError as err:
        parser.error(str(err))
    if args.distributed:
        try:
            parallel.initialize(args.coordinator, args.num_processes, args.process_id)
        except ValueError as err:
            parser.error(str(err))
    elif args.coordinator or args.num_processes is not None or args.process_id is not None:
        parser.error("--coordinator, --num-processes and --process-id need --distributed")
    if not args.no_compile_cache:
        jax.config.update("jax_compilation_cache_dir", args.compile_cache)
        # every compile, however short: a process's small programs (the checkpoints' digests, the
        # host transfers) each compile in well under JAX's default threshold of a second, and every
        # resume or rerun compiled them again (~0.6 s of a tiny warm Pendulum run's 3.7 s of CPU)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        program_cache.enable(os.path.join(args.compile_cache, program_cache.SUBDIR))
    if not parallel.is_writer():  # process 0 writes every file
        files.disable_writes()


def add_logging_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("curves", "TensorBoard (on by default) and Weights & Biases")
    group.add_argument("--tensorboard", default=None, metavar="DIR",
                       help="TensorBoard event files, one series per (method, seed) "
                            "(default: <run folder>/tensorboard)")
    group.add_argument("--no-tensorboard", action="store_true", help="write no TensorBoard files")
    group.add_argument("--wandb", default=None, metavar="PROJECT",
                       help="also log the same series to Weights & Biases (needs the wandb package)")


def make_logger(args, run_dir: str | None, labels, seeds, config):
    """The sweep's `tensorboard.SweepLogger` (None when neither TensorBoard nor wandb is wanted, or
    on a process that writes no files). With `run_dir` None only checks that wandb can be had."""
    from jcpl_jax.running import parallel, tensorboard

    if run_dir is None:
        if args.wandb:
            try:
                import wandb  # noqa: F401
            except ImportError:
                raise ValueError("--wandb needs the wandb package (pip install wandb)") from None
        return None
    folder = None if args.no_tensorboard else (args.tensorboard or os.path.join(run_dir, "tensorboard"))
    if not parallel.is_writer() or (folder is None and not args.wandb):
        return None
    return tensorboard.SweepLogger(folder, labels, seeds, config, wandb_project=args.wandb, wandb_dir=run_dir)


def fail(prog: str, message: str, status: int) -> int:
    print(f"{prog}: error: {message}", file=sys.stderr)
    return status


def stopped(prog: str, err: BaseException, then: str) -> int:
    """One line and the exit status of a command whose sweep stopped early (`STOPPED`): interrupted
    (128 + signal), NaN/Inf (3), Q diverged (4); `then` says what to do next."""
    from jcpl_jax.running import guard, sweep

    if isinstance(err, guard.Interrupted):
        print(f"{prog}: {err}; {then}", file=sys.stderr)
        return 128 + err.signum
    status = EXIT_NONFINITE if isinstance(err, sweep.NonFiniteError) else EXIT_DIVERGED
    return fail(prog, f"{err}; the last good checkpoint is kept; {then}", status)


def lost_peer(prog: str, err: BaseException) -> int:
    """A job of several processes whose peer went away: one line, then exit at once (JAX's own
    shutdown would wait for the lost process and abort)."""
    from jcpl_jax.running import parallel

    print(f"{prog}: error: {parallel.describe_failure(err)}", file=sys.stderr, flush=True)
    os._exit(EXIT_FAILED)
