"""A sweep: its runs (one row per method label and seed), what it records, what it returns.

`make_sweep` lays a sweep's runs out as data: each run's method flags, training contexts and
seed (padded to the device count); `Records` is what the driver keeps of them on the host (and
in every checkpoint), `SweepResult` what it returns. `driver.run_sweep` trains a sweep,
`resume` reads one back from its run folder.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jcpl_jax import envs, faults
from jcpl_jax.config import RunConfig
from jcpl_jax.algorithm import agent as agent_lib
from jcpl_jax.algorithm import methods
from jcpl_jax.algorithm.loop import Budget, IterationMetrics, RunState
from jcpl_jax.algorithm.methods import Method
from jcpl_jax.running import parallel
from jcpl_jax.running.programs import Trainer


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
    train_contexts: np.ndarray  # (runs + padding, K) or (runs + padding, K, d)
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
    contexts = envs.contexts_for(config)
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


def failure_reason(err: BaseException) -> str:
    """The `failed: ...` status of a run folder whose sweep raised `err`."""
    if isinstance(err, (NonFiniteError, DivergedError)):
        return str(err)
    return parallel.describe_failure(err)


@dataclasses.dataclass
class Resumed:
    """Where a sweep stands in a checkpoint: state, records and learning iterations done."""

    state: RunState
    records: Records
    learn_iters_done: int
