"""A run folder read back: its config and runs, its checkpoints restored (the newest readable
one), and a folder made ready to train into or to continue."""

from __future__ import annotations

import os
import sys

import jax
import numpy as np

from jcpl_jax import __version__, files
from jcpl_jax.config import RunConfig
from jcpl_jax.algorithm.loop import RunState
from jcpl_jax.running import checkpoint as checkpoint_lib
from jcpl_jax.running import run_folder
from jcpl_jax.running.checkpoint import Checkpointer
from jcpl_jax.running.programs import Trainer
from jcpl_jax.running.sweep import abstract_records, for_trainer, init_inputs, make_sweep, Resumed, specialised, Sweep


def written_by(run_dir: str) -> str | None:
    """The jcpl_jax version a run folder's config.json records (None: written before it did)."""
    try:
        return files.read_json(os.path.join(run_dir, "config.json")).get("jcpl_jax")
    except (OSError, ValueError, AttributeError):
        return None


def restore_error(err: Exception, limit: int = 200, run_dir: str | None = None) -> str:
    """One short line for a checkpoint orbax could not restore (its messages can hold the whole
    state tree); a state of another structure is named as what it is: another version's (both
    versions named) or, from this version, another config's."""
    first = str(err).splitlines()[0] if str(err) else ""
    detail = f"{first[:limit]}{' ...' if len(first) > limit else ''}"
    if "Structure mismatch" in first or "not found in metadata" in first:
        version = None if run_dir is None else written_by(run_dir)
        if version == __version__:
            return f"its state is structured differently from this config's (written by this version): {detail}"
        by = "an older jcpl_jax (one that did not record its version)" if version is None else f"jcpl_jax {version}"
        return f"its state was written by {by}, and this is jcpl_jax {__version__}: {detail}"
    return f"{type(err).__name__}: {detail}"


def restore_checkpoint(trainer: Trainer, sweep: Sweep, checkpointer: Checkpointer,
                       step: int | None = None, fall_back: bool = True) -> Resumed:
    """The newest readable checkpoint of `sweep`, or checkpoint `step` (learning iterations done);
    raises ValueError if none can be read. `fall_back` (a resume): a damaged newest checkpoint is
    deleted, with a warning that says how much training the one before repeats; without it (a
    reader: evaluate, render, load_policy) a damaged newest checkpoint is refused by name and
    nothing is deleted, so that an older state is never evaluated in its place."""
    steps = sorted(checkpointer.all_steps(), reverse=True)
    if not fall_back:
        steps = steps[:1]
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
            errors.append(f"checkpoint {step} ({restore_error(err, run_dir=os.path.dirname(checkpointer.directory))})")
    else:
        if not fall_back and errors:
            raise ValueError(f"the newest checkpoint of {checkpointer.directory} is damaged: {errors[0]}; an older "
                             f"one is not evaluated in its place")
        raise ValueError(f"no checkpoint in {checkpointer.directory} can be restored: {'; '.join(errors)}")
    for damaged in steps[:len(errors)]:  # newer than the one restored, and unreadable
        checkpointer.delete(damaged)
    if errors:
        repeated = (steps[0] - step) * trainer.budget.num_envs
        print(f"warning: {errors[0]} is damaged and was deleted; resuming from checkpoint {step}, which repeats "
              f"{repeated} env steps of training", file=sys.stderr)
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
        run_folder.prepare_run_dir(out, config, sweep.labels, sweep.seeds, trainer.resolved())
        return Checkpointer(ckpt_dir), None
    if files.writes_enabled():  # process 0 of a job of several
        files.remove_temporaries(out)
        removed = checkpoint_lib.remove_incomplete(ckpt_dir)
        if removed:
            print(f"removed incomplete checkpoint(s) {', '.join(removed)} of {out}", file=sys.stderr)
    checkpointer = Checkpointer(ckpt_dir)
    resumed = restore_checkpoint(trainer, sweep, checkpointer) if checkpointer.all_steps() else None
    if resumed is None:
        print(f"{out} holds no complete checkpoint yet: starting it afresh from its saved config", file=sys.stderr)
    files.drop_manifest(out)  # its files are about to be rewritten (only now: a refused resume changes nothing)
    return checkpointer, resumed


def read_run(run_dir: str) -> tuple[RunConfig, list[str], list[int]]:
    """The config, run labels and seeds a run folder was made with (raises ValueError/FileNotFoundError)."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{run_dir} is not a run folder (no config.json)")
    files.verify(run_dir, ["config.json"])  # DamagedFile (a ValueError) if its bytes changed since written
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
    return restore_checkpoint(trainer, sweep, Checkpointer(ckpt_dir), fall_back=False).state
