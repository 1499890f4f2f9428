"""The impure driver of a sweep: progress, checkpoints, exact resume, non-finite and divergence guards.

`run_sweep` owns everything that is not a pure function: it calls the compiled programs of a
`train.Trainer` chunk by chunk, records per-iteration metrics on the host, checks losses and
parameters for NaN/Inf after each chunk (stopping, or recording the run and training on:
`nonfinite`), saves orbax checkpoints (after the warm-up, every
`checkpoint_every` env steps and at the end), and, inside the command's `guard.RunGuard`, turns
SIGINT/SIGTERM in the learning phase into a checkpoint at the next chunk boundary. The programs are deterministic, so a run resumed from any checkpoint ends
bitwise where the uninterrupted run ends.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import sys
import time
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jcpl_jax import agent as agent_lib
from jcpl_jax import checkpoint as checkpoint_lib
from jcpl_jax import divergence, envs, faults, guard, methods, nonfinite, parallel, results, timeline
from jcpl_jax import files
from jcpl_jax import metrics as metrics_lib
from jcpl_jax.checkpoint import Checkpointer
from jcpl_jax.config import RunConfig
from jcpl_jax.methods import Method
from jcpl_jax.programs import Budget, IterationMetrics, RunState, Trainer


class NonFiniteError(Exception):
    """A loss or parameter went NaN/Inf; the last good checkpoint was kept."""


class DivergedError(Exception):
    """A run's Q left its bound and the sweep was asked to stop (`stop_on_divergence`); the last
    checkpoint before it was kept."""


@dataclasses.dataclass
class Sweep:
    """What the CLI and the experiments hand to `run_sweep`: one row per run.

    `labels` and `seeds` name the real runs; `methods` and `train_contexts` hold `padding` more
    rows, copies of the last run, so that the runs axis divides by the device count. Padded runs
    are computed and never reported.
    """

    labels: list[str]  # method label of each run
    seeds: list[int]
    methods: Method  # stacked, leading axis = runs + padding
    train_contexts: np.ndarray  # (runs + padding, K)
    padding: int = 0

    @property
    def runs(self) -> int:
        return len(self.seeds)

    def keys(self) -> np.ndarray:
        """(runs + padding, 2) training keys: PRNGKey(seed) of each run."""
        seeds = self.seeds + [self.seeds[-1]] * self.padding
        return np.stack([np.asarray(jax.random.PRNGKey(s)) for s in seeds])

    def run_name(self, i: int) -> str:
        return f"run {i} (method {self.labels[i]}, seed {self.seeds[i]})"


def make_sweep(config: RunConfig, labels: Sequence[str], seeds: Sequence[int], multiple_of: int = 1) -> Sweep:
    """Runs for every (method label, seed) pair, labels outermost (see `methods.parse_label`),
    padded to a multiple of `multiple_of` runs (the device count)."""
    contexts = envs.contexts_of(config.env)
    names, run_seeds, specs, ctx = [], [], [], []
    for label in labels:
        name, options = methods.parse_label(
            label, encoder_grad=config.encoder_grad, predictive_variant=config.predictive_variant,
            explicit_context=config.explicit_context)
        spec = methods.make_method(name, contexts, **options)
        for seed in seeds:
            names.append(label)
            run_seeds.append(int(seed))
            specs.append(spec)
            ctx.append(methods.train_contexts(name, contexts))
    padding = -len(specs) % multiple_of
    specs += specs[-1:] * padding
    ctx += ctx[-1:] * padding
    ctx = np.stack(ctx)
    ctx[[r for r in faults.runs("nonfinite-run") if r < len(ctx)]] = np.nan  # the reliability tests' NaN
    return Sweep(names, run_seeds, methods.stack(specs), ctx, padding)


def for_trainer(config: RunConfig, labels: Sequence[str], seeds: Sequence[int], trainer: Trainer) -> Sweep:
    """`make_sweep`, padded for the devices of `trainer`."""
    return make_sweep(config, labels, seeds, multiple_of=trainer.runs.size)


def init_inputs(trainer: Trainer, sweep: Sweep):
    """The init program's arguments, placed on the trainer's devices."""
    return trainer.runs.put((sweep.methods, np.asarray(sweep.train_contexts), sweep.keys()))


def specialised(sweep: Sweep) -> Method | None:
    """The sweep's one method, if all its runs share one label (else None: keep it traced)."""
    if len(set(sweep.labels)) != 1:
        return None
    return jax.tree.map(lambda x: x[0], sweep.methods)


class Progress:
    """One status line per chunk on stderr: steps, throughput, latest return and losses."""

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
                f"| {rate} steps/s (sweep) | return {shown} | critic loss {critic_loss:8.3f} "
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


class Records(NamedTuple):
    """What a sweep has recorded so far, on the host (and in every checkpoint)."""

    iterations: IterationMetrics  # [runs, iterations, ...] per-iteration metrics
    identification_loss: np.ndarray  # [runs, identification_steps] two-phase predictive fit (0: other methods)


def abstract_records(trainer: Trainer, runs: int) -> Records:
    """Shapes of a sweep's full records (padding included)."""
    it, n = trainer.budget.iterations, trainer.budget.num_envs
    f32 = lambda *shape: jax.ShapeDtypeStruct((runs, it) + shape, jnp.float32)
    update = agent_lib.UpdateMetrics(*([f32()] * len(agent_lib.UpdateMetrics._fields)))
    iterations = IterationMetrics(f32(n), jax.ShapeDtypeStruct((runs, it, n), jnp.int32),
                                  jax.ShapeDtypeStruct((runs, it, n), jnp.bool_), update)
    steps = trainer.config.encoder.identification_steps
    return Records(iterations, jax.ShapeDtypeStruct((runs, steps), jnp.float32))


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


@dataclasses.dataclass
class SweepResult:
    state: RunState  # final state of every run, padding included (on device)
    metrics: IterationMetrics  # host arrays, [runs, iterations, ...], real runs only
    identification_loss: np.ndarray  # [runs, identification_steps], real runs only
    diverged_at: np.ndarray  # [runs] env step at which Q first left its bound, -1 if never (divergence)
    nonfinite_at: np.ndarray  # [runs] env step by which a value went NaN/Inf (`nonfinite`), -1 if never
    budget: Budget
    timings: dict  # seconds: compile_warmup, warmup, compile_learn, learn, checkpoint
    labels: list[str] = dataclasses.field(default_factory=list)  # method label of each run
    seeds: list[int] = dataclasses.field(default_factory=list)  # seed of each run
    evaluation: Any = None  # evaluation.Evaluation of the trained runs, where `api.train_sweep` evaluated
    trainer: Any = dataclasses.field(default=None, repr=False)  # the programs that trained it
    sweep: Any = dataclasses.field(default=None, repr=False)  # its runs (padding included)


def diverged_at(trainer: Trainer, records: IterationMetrics, upto: int) -> np.ndarray:
    """[runs] env step at which each run's Q first left its bound in iterations [0, upto), -1 if never."""
    b = trainer.budget
    u = records.update
    learning = np.arange(upto) >= b.warmup_iters
    first = divergence.first_divergence(u.q[:, :upto], u.alpha[:, :upto], learning, trainer.env,
                                        trainer.config.sac.gamma)
    return np.where(first >= 0, (first + 1) * b.num_envs, -1)


@dataclasses.dataclass
class Resumed:
    """Where a sweep stands in a checkpoint: state, records and learning iterations done."""

    state: RunState
    records: Records
    learn_iters_done: int


def restore_error(err: Exception, limit: int = 200) -> str:
    """One short line for a checkpoint orbax could not restore (its messages can hold the whole
    state tree); a state of another structure is named as what it most likely is."""
    first = str(err).splitlines()[0] if str(err) else ""
    if "Structure mismatch" in first or "not found in metadata" in first:
        return (f"its state is structured differently from this version's, most likely written by an "
                f"older jcpl_jax: {first[:limit]}{' ...' if len(first) > limit else ''}")
    return f"{type(err).__name__}: {first[:limit]}{' ...' if len(first) > limit else ''}"


def restore_checkpoint(trainer: Trainer, sweep: Sweep, checkpointer: Checkpointer,
                       step: int | None = None) -> Resumed:
    """The newest readable checkpoint of `sweep` (falling back to the one before if the newest is
    damaged), or checkpoint `step` (learning iterations done); raises ValueError if none can be read."""
    steps = sorted(checkpointer.all_steps(), reverse=True)
    if step is not None:
        if step not in steps:
            raise ValueError(f"{checkpointer.directory} holds no checkpoint {step} (it holds {sorted(steps)})")
        steps = [step]
    if not steps:
        raise ValueError(f"{checkpointer.directory} holds no checkpoint")
    abstract = trainer.abstract_state(init_inputs(trainer, sweep))
    errors = []
    for step in steps:
        try:
            state, records, meta = checkpointer.restore(step, abstract,
                                                        abstract_records(trainer, sweep.runs + sweep.padding))
            break
        except Exception as err:  # orbax raises many types for a damaged checkpoint
            errors.append(f"checkpoint {step} ({restore_error(err)})")
    else:
        raise ValueError(f"no checkpoint in {checkpointer.directory} can be restored: {'; '.join(errors)}")
    for damaged in steps[:len(errors)]:  # newer than the one restored, and unreadable
        checkpointer.delete(damaged)
    if errors:
        print(f"warning: {errors[0]} is damaged and was deleted; resuming from checkpoint {step}", file=sys.stderr)
    if meta.get("labels") != sweep.labels or meta.get("seeds") != sweep.seeds:
        raise ValueError(f"the checkpoint in {checkpointer.directory} holds other runs "
                         f"({meta.get('labels')}, seeds {meta.get('seeds')})")
    if meta.get("padding", 0) != sweep.padding:
        raise ValueError(f"the checkpoint in {checkpointer.directory} was written on another number of devices "
                         f"(padding {meta.get('padding', 0)} runs, now {sweep.padding})")
    return Resumed(state, jax.tree.map(np.array, records), int(meta["learn_iters_done"]))


def open_run_folder(trainer: Trainer, sweep: Sweep, config: RunConfig, out: str,
                    resume: bool) -> tuple[Checkpointer, Resumed | None]:
    """A sweep's run folder, ready to train into: a new one prepared (config, status), or with
    `resume` an existing one cleaned of half-written files and incomplete checkpoints, with where
    its newest checkpoint stands (None: it holds none yet and starts afresh, saying so)."""
    ckpt_dir = os.path.join(out, "checkpoint")
    if not resume:
        results.prepare_run_dir(out, config, sweep.labels, sweep.seeds)
        return Checkpointer(ckpt_dir), None
    if files.writes_enabled():  # process 0 of a job of several
        files.remove_temporaries(out)
        removed = checkpoint_lib.remove_incomplete(ckpt_dir)
        if removed:
            print(f"removed incomplete checkpoint(s) {', '.join(removed)} of {out}", file=sys.stderr)
    checkpointer = Checkpointer(ckpt_dir)
    if checkpointer.all_steps():
        return checkpointer, restore_checkpoint(trainer, sweep, checkpointer)
    print(f"{out} holds no complete checkpoint yet: starting it afresh from its saved config", file=sys.stderr)
    return checkpointer, None


def failure_reason(err: BaseException) -> str:
    """The `failed: ...` status of a run folder whose sweep raised `err`."""
    if isinstance(err, (NonFiniteError, DivergedError)):
        return str(err)
    return parallel.describe_failure(err)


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
    bar = Progress(f"{trainer.config.env} {'+'.join(dict.fromkeys(sweep.labels))}", b.env_steps, sweep.runs,
                   progress and parallel.is_writer())  # one progress line per job, process 0's
    timings = {"checkpoint": 0.0}
    every = math.ceil(checkpoint_every / b.num_envs) if checkpoint_every > 0 else 0

    def save(done: int, state, records, wait: bool = True):
        """wait=False: the write goes on behind the next learning chunk (`Checkpointer.save`)."""
        if checkpointer is not None:
            t0 = time.perf_counter()
            checkpointer.save(done, state, records, {"learn_iters_done": done, "labels": sweep.labels,
                                                     "seeds": sweep.seeds, "padding": sweep.padding}, wait=wait)
            timings["checkpoint"] += time.perf_counter() - t0

    def train(g: guard.RunGuard) -> SweepResult:
        inputs = init_inputs(trainer, sweep)
        programs = trainer.start_compiling(inputs, eval_episodes, eval_rows)
        if start is not None:
            state, records, done = start.state, start.records, start.learn_iters_done
        else:
            records = jax.tree.map(lambda a: np.zeros(a.shape, a.dtype),
                                   abstract_records(trainer, sweep.runs + sweep.padding))
            t0 = time.perf_counter()
            g.set_phase("compilation")
            faults.point("compile")
            init, warm = programs["init"].result(), programs["warmup"].result()
            timings["compile_warmup"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            g.set_phase("warm-up")
            state = init(*inputs)
            faults.point("warmup")
            state, (m, identification_loss) = warm(state)
            _store(records.iterations, trainer.runs.host(m), 0, b.warmup_iters)
            records.identification_loss[:] = trainer.runs.host(identification_loss)
            timings["warmup"] = time.perf_counter() - t0
            done = 0
            save(0, state, records, wait=False)
        # runs recorded as non-finite so far (record mode): a resumed sweep finds them in its records;
        # a fresh one names them after its first learning chunk (checked as in the stop mode)
        recorded = set() if start is None else set(np.flatnonzero(nonfinite.first_nonfinite(
            records.iterations, b.warmup_iters + done, b.num_envs)[:sweep.runs] >= 0).tolist())
        bar.show((b.warmup_iters + done) * b.num_envs, _recent_return(records.iterations, b.warmup_iters + done), 0.0)

        t0 = time.perf_counter()
        g.set_phase("compilation")
        learn = programs["learn_chunk"].result()
        timings["compile_learn"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        with g.polling("learning"):
            for first in range(done, b.learn_iters, b.chunk_iters):
                faults.point("chunk")
                n = min(b.chunk_iters, b.learn_iters - first)
                t_chunk = time.perf_counter()
                state, m = learn(state, jnp.int32(first), jnp.int32(n))
                m = trainer.runs.host(m)
                timeline.add(f"{trainer.config.env}: learning chunk", t_chunk, time.perf_counter(), env_steps=n * b.num_envs)
                at = b.warmup_iters + first
                _store(records.iterations, m, at, n)
                steps = (at + n) * b.num_envs
                # before saving: in the stop mode the last checkpoint stays a good one
                recorded |= set(check_finite(sweep, trainer.runs.host(_finite_params(state.agent.params)), m, n,
                                             steps, recorded if nonfinite_mode == "record" else None))
                flagged = diverged_at(trainer, records.iterations, at + n)[:sweep.runs]
                if stop_on_divergence and (flagged >= 0).any():
                    which = "; ".join(f"{sweep.run_name(int(r))} at env step {flagged[r]}"
                                      for r in np.flatnonzero(flagged >= 0))
                    raise DivergedError(f"Q left the bound its rewards allow in {(flagged >= 0).sum()} of "
                                        f"{sweep.runs} runs: {which}")
                finished = first + n == b.learn_iters
                if finished or g.received or (every and (first + n) // every > first // every):
                    save(first + n, state, records, wait=(finished and wait_for_last) or bool(g.received))
                bar.show(steps, _recent_return(records.iterations, at + n), metrics_lib.finite_mean(np.asarray(m.update.critic_loss)[:, :n]),
                         final=finished, diverged=int((flagged >= 0).sum()), nonfinite=len(recorded))
                if logger is not None:
                    logger.chunk(steps, jax.tree.map(lambda x: x[:sweep.runs], m), n, bar.rate)
                if g.received and not finished:
                    raise guard.Interrupted(g.received, "learning", steps)
        timings["learn"] = time.perf_counter() - t0
        real = jax.tree.map(lambda r: r[:sweep.runs], records)  # padded runs dropped
        bad_at = nonfinite.first_nonfinite(real.iterations, b.iterations, b.num_envs)
        bad_at[[r for r in recorded if bad_at[r] < 0]] = b.env_steps  # only the final parameters went bad
        return SweepResult(state, real.iterations, real.identification_loss,
                           diverged_at(trainer, real.iterations, b.iterations), bad_at, b, timings,
                           list(sweep.labels), list(sweep.seeds), trainer=trainer, sweep=sweep)

    g = guard.active()
    with contextlib.nullcontext(g) if g is not None else guard.RunGuard(hard_exit=False) as g:
        try:
            return train(g)
        except BaseException:
            if checkpointer is not None:  # the last periodic checkpoint, still being written, is a good one
                with contextlib.suppress(Exception):
                    checkpointer.wait()
            raise


def read_run(run_dir: str) -> tuple[RunConfig, list[str], list[int]]:
    """The config, run labels and seeds a run folder was made with (raises ValueError/FileNotFoundError)."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{run_dir} is not a run folder (no config.json)")
    try:
        saved = files.read_json(path)
        return RunConfig.from_dict(saved["config"]), saved["labels"], saved["seeds"]
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path} is corrupt: {err}") from None


def load_run(run_dir: str) -> tuple[Trainer, Sweep, RunConfig]:
    """The trainer, sweep and config of a run folder (raises ValueError/FileNotFoundError)."""
    config, labels, seeds = read_run(run_dir)
    sweep = make_sweep(config, list(dict.fromkeys(labels)), list(dict.fromkeys(seeds)))
    if sweep.labels != labels or sweep.seeds != seeds:
        raise ValueError(f"{run_dir}: its runs are not a (label x seed) grid")
    trainer = Trainer(config, static_method=specialised(sweep))
    return trainer, for_trainer(config, list(dict.fromkeys(labels)), list(dict.fromkeys(seeds)), trainer), config


def restore_state(trainer: Trainer, sweep: Sweep, run_dir: str) -> RunState:
    """The latest state of a run folder (raises FileNotFoundError or ValueError)."""
    ckpt_dir = os.path.join(run_dir, "checkpoint")
    if not os.path.isdir(ckpt_dir):
        raise FileNotFoundError(f"{run_dir} has no checkpoint (train it first)")
    return restore_checkpoint(trainer, sweep, Checkpointer(ckpt_dir)).state
