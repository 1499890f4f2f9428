"""The impure driver of a sweep: progress, checkpoints, exact resume, non-finite and divergence guards.

`run_sweep` owns everything that is not a pure function: it calls the compiled programs of a
`programs.Trainer` chunk by chunk, records per-iteration metrics on the host, checks losses and
parameters for NaN/Inf after each chunk (stopping, or recording the run and training on:
`nonfinite`), saves orbax checkpoints (after the warm-up, every `checkpoint_every` env steps and
at the end), and, inside the command's `guard.RunGuard`, turns SIGINT/SIGTERM in the learning
phase into a checkpoint at the next chunk boundary. The programs are deterministic, so a run
resumed from any checkpoint ends bitwise where the uninterrupted run ends.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from jcpl_jax import faults
from jcpl_jax.algorithm import agent as agent_lib
from jcpl_jax.algorithm.loop import IterationMetrics
from jcpl_jax.measures import metrics as metrics_lib
from jcpl_jax.measures import divergence, nonfinite
from jcpl_jax.running import guard, parallel, timeline
from jcpl_jax.running.checkpoint import Checkpointer
from jcpl_jax.running.programs import Trainer
from jcpl_jax.running.sweep import (abstract_records, DivergedError, init_inputs, NonFiniteError, Records, Resumed, Sweep,
                                    SweepResult)


class Progress:
    """One status line per chunk on stderr: steps, throughput, the return of the latest training
    episodes (not the zero-shot score, which `train` prints at its end) and losses."""

    def __init__(self, label: str, total_steps: int, runs: int, enabled: bool = True):
        self.label, self.total, self.runs, self.enabled = label, total_steps, runs, enabled
        self.start = self.last_time = time.perf_counter()
        self.last_steps: int | None = None  # the first line has no rate
        self.rate: float | None = None
        self.tty = sys.stderr.isatty()

    def show(self, steps: int, ret: float, critic_loss: float, final: bool = False, diverged: int = 0,
             nonfinite: int = 0) -> None:
        """`steps` per run so far; the rate is that of the steps since the previous line."""
        now = time.perf_counter()
        self.rate = None if self.last_steps is None else \
            (steps - self.last_steps) * self.runs / max(now - self.last_time, 1e-9)  # env steps/s, sweep
        self.last_time, self.last_steps = now, steps
        if not self.enabled:
            return
        rate = "       -" if self.rate is None else f"{self.rate:8.0f}"
        shown = "        -" if np.isnan(ret) else f"{ret:9.2f}"  # nan: no episode has ended yet
        line = (f"[{self.label}] {steps:>7d}/{self.total} env steps {100 * steps / self.total:5.1f}% "
                f"| {rate} steps/s (sweep) | train return {shown} | critic loss {critic_loss:8.3f} "
                f"| {now - self.start:6.1f} s" + (f" | Q diverged in {diverged}/{self.runs} runs" if diverged else "")
                + (f" | non-finite in {nonfinite}/{self.runs} runs" if nonfinite else ""))
        end = "\n" if (final or not self.tty) else ""
        print(("\r" if self.tty else "") + line, end=end, file=sys.stderr, flush=True)


def _recent_return(metrics: IterationMetrics, upto: int) -> float:
    """Mean return of the episodes that ended in the latest iteration (before `upto`) where any did
    (finite returns only: a recorded non-finite run does not blank the line)."""
    ended = np.flatnonzero(np.any(metrics.episode_done[:, :upto], (0, 2)))
    if ended.size == 0:
        return float("nan")
    t = ended[-1]
    done = metrics.episode_done[:, t] & np.isfinite(metrics.episode_return[:, t])
    return float(np.sum(np.where(done, metrics.episode_return[:, t], 0)) / np.sum(done)) if done.any() else float("nan")


def _store(records: IterationMetrics, chunk: IterationMetrics, at: int, n: int) -> None:
    for r, c in zip(jax.tree.leaves(records), jax.tree.leaves(chunk)):
        r[:, at:at + n] = np.asarray(c)[:, :n]


@jax.jit
def _finite_params(params: agent_lib.AgentParams) -> dict[str, jax.Array]:
    """Per run (leading axis), whether every parameter of each network is finite."""
    def all_finite(tree):
        leaves = [jnp.all(jnp.isfinite(x).reshape(x.shape[0], -1), 1) for x in jax.tree.leaves(tree)]
        return jnp.all(jnp.stack(leaves), 0)
    return {f.name: all_finite(getattr(params, f.name)) for f in dataclasses.fields(params)}


def check_finite(sweep: Sweep, params_ok: dict, chunk: IterationMetrics, n: int, step: int,
                 recorded: set[int] | None = None) -> dict[int, list[str]]:
    """Raises NonFiniteError naming the step, every run whose values went NaN/Inf and the
    quantities that did (`nonfinite.bad_quantities`; padded runs left out). With `recorded` (the
    runs the `record` mode holds already, possibly none) it warns instead and returns the new ones,
    run -> quantities.

    params_ok: `_finite_params` of the state, on the host; chunk: the chunk's metrics, on the host.
    """
    bad = {r: q for r, q in nonfinite.bad_quantities(params_ok, chunk, n).items()
           if r < sweep.runs and r not in (recorded or ())}  # padded runs copy the last real one
    which = "; ".join(f"{sweep.run_name(r)}: {', '.join(q)}" for r, q in sorted(bad.items()))
    if bad and recorded is None:
        raise NonFiniteError(f"non-finite values by env step {step} in {len(bad)} of {sweep.runs} runs: {which}")
    if bad:
        print(f"warning: non-finite values by env step {step} in {which}; recorded: "
              f"{'it trains' if len(bad) == 1 else 'they train'} on, and the measures leave "
              f"{'it' if len(bad) == 1 else 'them'} out", file=sys.stderr)
    return bad


def diverged_at(trainer: Trainer, records: IterationMetrics, upto: int) -> np.ndarray:
    """[runs] env step at which each run's Q first left its bound in iterations [0, upto), -1 if never."""
    b = trainer.budget
    u = records.update
    learning = np.arange(upto) >= b.warmup_iters
    first = divergence.first_divergence(u.q[:, :upto], u.alpha[:, :upto], learning, trainer.env,
                                        trainer.config.sac.gamma)
    return np.where(first >= 0, (first + 1) * b.num_envs, -1)


def run_sweep(trainer: Trainer, sweep: Sweep, progress: bool = True, checkpointer: Checkpointer | None = None,
              checkpoint_every: int = 0, start: Resumed | None = None, nonfinite_mode: str = "stop",
              stop_on_divergence: bool = False, eval_episodes: int = 0, eval_rows: int = 0,
              logger=None, wait_for_last: bool = True) -> SweepResult:
    """Trains every run of `sweep` to the end of its budget.

    checkpoint_every: env steps between checkpoints (0: only after the warm-up and at the end);
    start: continue from a checkpoint (`restore_checkpoint`) instead of starting afresh;
    nonfinite_mode: when a run's loss, return or parameter goes NaN/Inf, `stop` with NonFiniteError
    (the last checkpoint stays a good one), or `record` it and train on (a warning names it;
    `SweepResult.nonfinite_at`; see `nonfinite`);
    stop_on_divergence: stop with DivergedError when a run's Q leaves its bound (`divergence`);
    otherwise diverged runs are flagged (progress line, `SweepResult.diverged_at`) and go on;
    eval_episodes, eval_rows: also start compiling the evaluator that will follow (for `eval_rows`
    runs, default the sweep's), so that its compilation overlaps training;
    logger: receives each chunk's metrics (`logger.chunk(steps, metrics, n, steps_per_s)`, e.g.
    `tensorboard.SweepLogger`; its creator closes it);
    wait_for_last: False returns as soon as the final checkpoint is in host memory and leaves its
    write to disk to a background thread (`Checkpointer.save`): the caller must `checkpointer.wait()`
    before it marks the run finished (the grid evaluates meanwhile). The warm-up's checkpoint is
    always written behind the first learning chunk (in a job of one process: `Checkpointer.save`).
    Every program compiles in a background thread; `timings` counts only the time spent waiting.
    """
    if nonfinite_mode not in nonfinite.MODES:
        raise ValueError(f"nonfinite_mode must be one of {', '.join(nonfinite.MODES)}, got {nonfinite_mode!r}")
    b = trainer.budget
    run = _Run(trainer, sweep, checkpointer, nonfinite_mode, stop_on_divergence, wait_for_last, logger,
               every=math.ceil(checkpoint_every / b.num_envs) if checkpoint_every > 0 else 0,
               bar=Progress(f"{trainer.config.env} {'+'.join(dict.fromkeys(sweep.labels))}", b.env_steps, sweep.runs,
                            progress and parallel.is_writer()))  # one progress line per job, process 0's
    g = guard.active()
    with contextlib.nullcontext(g) if g is not None else guard.RunGuard(hard_exit=False) as g:
        try:
            inputs = init_inputs(trainer, sweep)
            programs = trainer.start_compiling(inputs, eval_episodes, eval_rows)
            _begin(run, programs, inputs, start, g)
            _learn(run, programs, g)
            return _result(run)
        except BaseException:
            if checkpointer is not None:  # the last periodic checkpoint, still being written, is a good one
                with contextlib.suppress(Exception):
                    checkpointer.wait()
            raise


@dataclasses.dataclass
class _Run:
    """What `run_sweep` carries from one piece to the next: the sweep's programs and options, and
    where it stands (`state` on the device, `records` on the host, learning iterations `done`)."""

    trainer: Trainer
    sweep: Sweep
    checkpointer: Checkpointer | None
    nonfinite_mode: str
    stop_on_divergence: bool
    wait_for_last: bool
    logger: object
    every: int  # learning iterations between periodic checkpoints (0: none)
    bar: Progress
    state: object = None  # RunState of every run (padding included)
    records: Records | None = None
    done: int = 0
    recorded: set = dataclasses.field(default_factory=set)  # runs the `record` mode holds as non-finite
    timings: dict = dataclasses.field(default_factory=lambda: {"checkpoint": 0.0})


def _save(run: _Run, done: int, wait: bool = True) -> None:
    """A checkpoint at `done` learning iterations; wait=False: written behind the next learning
    chunk (`Checkpointer.save`)."""
    if run.checkpointer is None:
        return
    t0 = time.perf_counter()
    sweep = run.sweep
    run.checkpointer.save(done, run.state, run.records, {"learn_iters_done": done, "labels": sweep.labels,
                                                         "seeds": sweep.seeds, "padding": sweep.padding}, wait=wait)
    run.timings["checkpoint"] += time.perf_counter() - t0


def _begin(run: _Run, programs: dict, inputs, start: Resumed | None, g: guard.RunGuard) -> None:
    """Where training starts: the checkpoint `start`, or init and the warm-up (checkpointed)."""
    trainer, b = run.trainer, run.trainer.budget
    if start is not None:
        run.state, run.records, run.done = start.state, start.records, start.learn_iters_done
    else:
        run.records = jax.tree.map(lambda a: np.zeros(a.shape, a.dtype),
                                   abstract_records(trainer, run.sweep.runs + run.sweep.padding))
        t0 = time.perf_counter()
        g.set_phase("compilation")
        faults.point("compile")
        init, warm = programs["init"].result(), programs["warmup"].result()
        run.timings["compile_warmup"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        g.set_phase("warm-up")
        run.state = init(*inputs)
        faults.point("warmup")
        run.state, (m, identification_loss) = warm(run.state)
        _store(run.records.iterations, trainer.runs.host(m), 0, b.warmup_iters)
        run.records.identification_loss[:] = trainer.runs.host(identification_loss)
        run.timings["warmup"] = time.perf_counter() - t0
        _save(run, 0, wait=False)
    # runs recorded as non-finite so far (record mode): a resumed sweep finds them in its records;
    # a fresh one names them after its first learning chunk (checked as in the stop mode)
    if start is not None:
        run.recorded = set(np.flatnonzero(nonfinite.first_nonfinite(
            run.records.iterations, b.warmup_iters + run.done, b.num_envs)[:run.sweep.runs] >= 0).tolist())
    upto = b.warmup_iters + run.done
    run.bar.show(upto * b.num_envs, _recent_return(run.records.iterations, upto), 0.0)


def _learn(run: _Run, programs: dict, g: guard.RunGuard) -> None:
    """The learning iterations left, chunk by chunk: each chunk's records checked (non-finite,
    divergence), checkpointed where due or asked for by a signal, shown and logged."""
    trainer, sweep, b = run.trainer, run.sweep, run.trainer.budget
    t0 = time.perf_counter()
    g.set_phase("compilation")
    learn = programs["learn_chunk"].result()
    run.timings["compile_learn"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    with g.polling("learning"):
        for first in range(run.done, b.learn_iters, b.chunk_iters):
            faults.point("chunk")
            n = min(b.chunk_iters, b.learn_iters - first)
            t_chunk = time.perf_counter()
            run.state, m = learn(run.state, jnp.int32(first), jnp.int32(n))
            m = trainer.runs.host(m)
            timeline.add(f"{trainer.config.env}: learning chunk", t_chunk, time.perf_counter(), env_steps=n * b.num_envs)
            at = b.warmup_iters + first
            _store(run.records.iterations, m, at, n)
            steps = (at + n) * b.num_envs
            # before saving: in the stop mode the last checkpoint stays a good one
            run.recorded |= set(check_finite(sweep, trainer.runs.host(_finite_params(run.state.agent.params)), m, n,
                                             steps, run.recorded if run.nonfinite_mode == "record" else None))
            flagged = diverged_at(trainer, run.records.iterations, at + n)[:sweep.runs]
            if run.stop_on_divergence and (flagged >= 0).any():
                which = "; ".join(f"{sweep.run_name(int(r))} at env step {flagged[r]}"
                                  for r in np.flatnonzero(flagged >= 0))
                raise DivergedError(f"Q left the bound its rewards allow in {(flagged >= 0).sum()} of "
                                    f"{sweep.runs} runs: {which}")
            finished = first + n == b.learn_iters
            if finished or g.received or (run.every and (first + n) // run.every > first // run.every):
                _save(run, first + n, wait=(finished and run.wait_for_last) or bool(g.received))
            run.bar.show(steps, _recent_return(run.records.iterations, at + n),
                         metrics_lib.finite_mean(np.asarray(m.update.critic_loss)[:, :n]),
                         final=finished, diverged=int((flagged >= 0).sum()), nonfinite=len(run.recorded))
            if run.logger is not None:
                run.logger.chunk(steps, jax.tree.map(lambda x: x[:sweep.runs], m), n, run.bar.rate)
            if g.received and not finished:
                raise guard.Interrupted(g.received, "learning", steps)
    run.timings["learn"] = time.perf_counter() - t0


def _result(run: _Run) -> SweepResult:
    """The finished sweep's result: its real runs' records (padding dropped) and flags."""
    trainer, sweep, b = run.trainer, run.sweep, run.trainer.budget
    real = jax.tree.map(lambda r: r[:sweep.runs], run.records)
    bad_at = nonfinite.first_nonfinite(real.iterations, b.iterations, b.num_envs)
    bad_at[[r for r in run.recorded if bad_at[r] < 0]] = b.env_steps  # only the final parameters went bad
    return SweepResult(run.state, real.iterations, real.identification_loss,
                       diverged_at(trainer, real.iterations, b.iterations), bad_at, b, run.timings,
                       list(sweep.labels), list(sweep.seeds), trainer=trainer, sweep=sweep)
