"""The paper's whole experimental grid in one process, pipelined so that the device rarely waits.

Per env, into <out>/<env>/:
1. one sweep of every method x seed as ONE compiled program (the method is traced data)
                                                              -> train/ (config, curves, checkpoint)
2. its zero-shot evaluation, and the `random` reference as more rows of the same evaluation
   program (uniform actions selected by data)                 -> train/scores.npz, references/
3. measures (IQM + CIs, profiles, AUC, random-forest MSE), the paper's tables 1, 2, 4 and the
   figures                                                     -> summary.json, tables.md, figures/
and <out>/summary.md with every env's tables, <out>/timings.json, <out>/timeline.{json,png} (what
ran when: each env's stages and program builds, `timeline`).

The pipeline (`run_grid`): env k+1's programs compile in background threads while env k trains
(XLA compiles on the host and releases the GIL; with the persistent compilation cache a re-run
skips most of it), and env k's measures and figures run in a worker process while env k+1
trains (on a machine with more than two cores; inline otherwise). Finished parts are read from
disk and skipped (their config must match); an unfinished or stale sweep continues from its last
checkpoint.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import json
import multiprocessing
import os
import sys
import time

import numpy as np

from jcpl_jax import faults, files
from jcpl_jax.config import RunConfig
from jcpl_jax.measures import nonfinite, references, report
from jcpl_jax.measures import tables as tables_lib
from jcpl_jax.running import sweep as sweep_lib
from jcpl_jax.running import driver, evaluate_runs, folder_lock, guard, parallel, restore, run_folder, timeline
from jcpl_jax.running.programs import Trainer


DEFAULT_METHODS = ("hidden", "explicit", "predictive", "jcpl", "default")


@dataclasses.dataclass(frozen=True)
class GridSettings:
    out: str  # results root
    labels: tuple[str, ...]  # method labels of every sweep (default among them)
    seeds: int
    episodes: int  # eval episodes per eval context
    reps: int = 2000  # bootstrap replications
    force: bool = False  # redo parts already on disk (each env folder moved aside first)
    checkpoint_every: int = 10_000
    latent_protocol: str = "episode-end"
    stop_on_divergence: bool = False
    nonfinite_mode: str = "record"  # a run that goes NaN/Inf: recorded, left out of the measures (`nonfinite`)
    workers: int | None = None  # measure processes; None: by the core count (0 on two cores: inline)
    interventions: bool = True  # evaluate every run again with its latent held (`interventions`)
    first_seed: int = 0  # seeds first_seed .. first_seed + seeds - 1: a seed group, complete on its own

    @property
    def seed_list(self) -> list[int]:
        return list(range(self.first_seed, self.first_seed + self.seeds))


def same_config(run_dir: str, config: RunConfig, labels: list[str], seeds: list[int]) -> str | None:
    """None if the run folder was made with this config and runs; else what differs."""
    saved = files.read_json(os.path.join(run_dir, "config.json"))
    old = RunConfig.from_dict(saved["config"]).to_dict()
    new = config.to_dict()
    same = lambda a, b: json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)  # NaN-safe
    diff = [k for k in new if not same(old.get(k), new[k])]
    if saved["labels"] != labels or saved["seeds"] != seeds:
        diff.append("runs (methods x seeds)")
    return ", ".join(diff) or None


class GridError(Exception):
    """A part of the grid on disk stands in the way (another config, another live process)."""


@dataclasses.dataclass
class EnvJob:
    """One env of the grid: its folders, programs and what is left to do."""

    env: str
    config: RunConfig
    env_dir: str
    train_dir: str
    trainer: Trainer | None = None  # None when its sweep has finished already
    sweep: sweep_lib.Sweep | None = None
    resume: bool = False


def plan(env: str, config: RunConfig, s: GridSettings) -> EnvJob:
    """What is on disk for `env` and what must run; raises GridError when the folder is in the way."""
    env_dir = os.path.join(s.out, env)
    job = EnvJob(env, config, env_dir, os.path.join(env_dir, "train"))
    if s.force and os.path.isdir(env_dir) and os.listdir(env_dir):
        # redone from nothing, and the old results kept whole until the user deletes them
        aside = run_folder.move_aside(env_dir)
        print(f"{env}: --force: moved the old {env_dir} aside to {aside}", file=sys.stderr)
    status = run_folder.get_status(job.train_dir)
    if status is not None and not s.force:
        run_seeds = [seed for _ in s.labels for seed in s.seed_list]  # labels outermost, as make_sweep
        differs = same_config(job.train_dir, config, _labels(s), run_seeds)
        if differs:
            raise GridError(f"{job.train_dir} was made with another config ({differs}); pass --force to redo it, "
                            f"or choose another --out")
        if status == "running" and not run_folder.is_stale(job.train_dir):
            info = run_folder.read_status(job.train_dir)
            raise GridError(f"{job.train_dir} is being trained by another live process (pid {info.get('pid')} on "
                            f"{info.get('host')}); wait for it or stop it first")
        if status == "running":
            print(f"{env}: {run_folder.describe_status(job.train_dir)}: resuming it", file=sys.stderr)
    job.resume = status in ("running", "failed") and not s.force
    if s.force or status != "finished":
        job.trainer = Trainer(config)  # method traced: one program for every method of the sweep
    return job


def _labels(s: GridSettings) -> list[str]:
    return [l for l in s.labels for _ in range(s.seeds)]


def prepare(job: EnvJob, s: GridSettings) -> EnvJob:
    """Builds the sweep and starts compiling its programs (training and evaluation) in the background."""
    if job.trainer is None:
        return job
    with timeline.span(f"{job.env}: prepare"):
        job.sweep = sweep_lib.for_trainer(job.config, list(s.labels), s.seed_list, job.trainer)
        rows = job.sweep.runs + job.sweep.padding
        job.trainer.start_compiling(sweep_lib.init_inputs(job.trainer, job.sweep), s.episodes,
                                    eval_rows=evaluate_runs.eval_rows(rows, s.seeds, job.trainer.runs.size),
                                    interventions=s.interventions)
    return job


def train_and_evaluate(job: EnvJob, s: GridSettings, g: guard.RunGuard, timings: dict, prepare_wait: float = 0.0) -> None:
    """The device part of one env: train its sweep (or continue it) and evaluate it together with
    the random reference; writes train/ and references/."""
    env, trainer, sweep = job.env, job.trainer, job.sweep
    os.makedirs(job.env_dir, exist_ok=True)
    checkpointer, start = restore.open_run_folder(trainer, sweep, job.config, job.train_dir, job.resume)
    g.track(job.train_dir)
    try:
        with timeline.span(f"{env}: train"):  # its compile waits included
            result = driver.run_sweep(trainer, sweep, checkpointer=checkpointer, checkpoint_every=s.checkpoint_every,
                                         start=start, stop_on_divergence=s.stop_on_divergence,
                                         nonfinite_mode=s.nonfinite_mode, wait_for_last=False)
        g.set_phase("writing files")
        run_folder.write_training(job.train_dir, job.config, sweep, result)
        t = result.timings
        timings[f"{env}: compile (waited for)"] = prepare_wait + t.get("compile_warmup", 0) + t["compile_learn"]
        timings[f"{env}: train"] = t.get("warmup", 0) + t["learn"]
        timings[f"{env}: checkpoints"] = t["checkpoint"]
        t0 = t_eval = time.perf_counter()
        g.set_phase("evaluation")
        seeds = s.seed_list
        trained, rand = evaluate_runs.evaluate_sweep(trainer, result.state, sweep, s.episodes, random_seeds=seeds)
        held = (evaluate_runs.evaluate_interventions(trainer, result.state, sweep, s.episodes, trained)
                if s.interventions else None)
        g.set_phase("writing files")
        evaluate_runs.write_scores(job.train_dir, env, trained, sweep.labels, sweep.seeds, s.episodes, job.config.steps,
                                job.config.ant_mass, interventions=held, contexts=trainer.contexts)
        run_folder.add_evaluation(job.train_dir, trained, result.nonfinite_at < 0)
        rand_dir = os.path.join(job.env_dir, "random")
        if parallel.is_writer():
            os.makedirs(rand_dir, exist_ok=True)
        evaluate_runs.write_scores(rand_dir, env, rand, ["random"] * len(seeds), seeds, s.episodes, None,
                                job.config.ant_mass, contexts=trainer.contexts)
        if parallel.is_writer():
            references.save(job.env_dir, "random", os.path.join(rand_dir, "scores.npz"))
        timings[f"{env}: evaluate + random reference"] = time.perf_counter() - t0
        t0 = time.perf_counter()  # the final checkpoint was written behind the evaluation
        checkpointer.wait()
        timings[f"{env}: checkpoints"] += time.perf_counter() - t0
        timeline.add(f"{env}: evaluate", t_eval, t0)
    except guard.Interrupted:
        _settle(checkpointer)
        raise
    except BaseException as err:
        _settle(checkpointer)
        g.finish(job.train_dir, "failed", sweep_lib.failure_reason(err))
        raise
    files.write_manifest(job.train_dir)
    g.finish(job.train_dir)


def _settle(checkpointer) -> None:
    """Lets a checkpoint still being written finish before the job stops (a failed write is the
    lesser news then: the checkpoints before it stay intact)."""
    with contextlib.suppress(Exception):
        checkpointer.wait()


def measures(env_dir: str, reps: int, latent_protocol: str, jobs: int = 1) -> tuple[dict, float]:
    """The host part of one env (in a worker process where there is one): the default reference,
    every measure, tables and figures (`jobs` processes fit its random forests). Returns (summary, seconds)."""
    t0 = time.perf_counter()
    faults.point("measures")
    train_dir = os.path.join(env_dir, "train")
    with np.load(os.path.join(train_dir, "scores.npz")) as f:
        labels, seeds = f["methods"].astype(str), f["seeds"]
    is_default = (labels == "default") & nonfinite.kept_rows(labels, seeds, nonfinite.left_out(train_dir))
    if not is_default.any():
        raise GridError(f"every default run of {train_dir} went non-finite (its summary.json names them): "
                        f"no default reference to normalise the scores by")
    references.save(env_dir, "default", os.path.join(train_dir, "scores.npz"), rows=is_default)
    if not os.path.exists(references.path(env_dir, "random")):
        raise GridError(f"{env_dir} has no random reference: run again with --force")
    summary = report.env_report(env_dir, reps=reps, latent_protocol=latent_protocol, jobs=jobs)  # with its manifest
    return summary, time.perf_counter() - t0


def _worker_init() -> None:
    os.environ["JAX_PLATFORMS"] = "cpu"  # a measures worker never touches the accelerator
    # Below the training process: its GPU loop is launch-bound, so a host core taken by a bootstrap
    # or a forest slows it (MountainCar trained at 14-18k env steps/s beside the measures of the
    # envs before it, 38k alone, on an H100). The forests' processes inherit this.
    os.nice(10)


def _measure_workers(workers: int | None) -> int:
    """Measure processes: `workers`, or by the core count (0 on two cores or fewer: inline)."""
    cores = os.cpu_count() or 1
    return (0 if cores <= 2 else min(4, cores // 4 or 1)) if workers is None else workers


def _forest_jobs(workers: int, envs: int) -> int:
    """Processes for an env's measures (bootstraps, forests, figures): with measure workers, the cores
    shared by the envs they may measure at once, this one and the `envs - 1` after it (the last env:
    every core, as nothing trains beside it and the grid waits for it); inline one, as the training
    that follows needs the cores."""
    return max(1, (os.cpu_count() or 1) // min(workers, envs)) if workers > 0 else 1


def run_grid(configs: dict[str, RunConfig], s: GridSettings, g: guard.RunGuard) -> tuple[list[dict], dict]:
    """Every env of `configs`, pipelined (see the module docstring); returns (summaries, timings).
    The results root is locked for the whole grid (`folder_lock`): a second grid into it is refused
    with GridError naming the first."""
    try:
        with folder_lock.held(s.out):
            return _run_grid(configs, s, g)
    except folder_lock.FolderBusy as err:
        raise GridError(str(err)) from None


def _run_grid(configs: dict[str, RunConfig], s: GridSettings, g: guard.RunGuard) -> tuple[list[dict], dict]:
    timings: dict[str, float] = {}
    faults.point("run-folder")
    jobs = [plan(env, config, s) for env, config in configs.items()]  # GridError before anything runs
    parallel.barrier("grid planned")  # every process read the env folders before process 0 writes
    prep = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="jcpl-prepare")
    workers = _measure_workers(s.workers) if parallel.is_writer() else 0
    pool = concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                                  initializer=_worker_init) if workers > 0 else None
    pending: dict[str, concurrent.futures.Future] = {}
    summaries: dict[str, dict] = {}
    ready = prep.submit(prepare, jobs[0], s)
    try:
        for k, job in enumerate(jobs):
            t0 = time.perf_counter()
            job = ready.result()
            waited = time.perf_counter() - t0
            if k + 1 < len(jobs):  # the next env compiles while this one trains
                ready = prep.submit(prepare, jobs[k + 1], s)
            if job.trainer is not None:
                # waited: the first env's whole preparation; a later env's, made while the one before
                # trained, only what was left of it then
                train_and_evaluate(job, s, g, timings, prepare_wait=waited)
            if not parallel.is_writer():
                continue
            if pool is None:
                g.set_phase("measures")
                with timeline.span(f"{job.env}: measures"):
                    summaries[job.env], seconds = measures(job.env_dir, s.reps, s.latent_protocol)
                timings[f"{job.env}: measures + figures"] = seconds
            else:
                pending[job.env] = pool.submit(measures, job.env_dir, s.reps, s.latent_protocol,
                                               _forest_jobs(workers, len(jobs) - k))
                pending[job.env].add_done_callback(  # from submitted to done
                    lambda _, env=job.env, t0=time.perf_counter(): timeline.add(f"{env}: measures (worker)", t0,
                                                                                 time.perf_counter()))
        t0 = time.perf_counter()
        g.set_phase("measures")
        for env, future in pending.items():
            summaries[env], seconds = future.result()
            timings[f"{env}: measures + figures (worker)"] = seconds
        if pending:
            timings["waiting for the last measures"] = time.perf_counter() - t0
    finally:
        prep.shutdown(wait=False, cancel_futures=True)
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)
    return [summaries[env] for env in configs if env in summaries], timings


def write_overview(out: str, summaries: list[dict], timings: dict, total: float, spans: list[dict] = ()) -> str:
    """<out>/summary.md (every env's tables), <out>/timings.json and, given the job's `timeline`
    spans, <out>/timeline.{json,png}; returns the tables."""
    tables = tables_lib.tables(summaries)
    files.atomic_write(os.path.join(out, "summary.md"), (tables + "\n").encode())
    files.write_json(os.path.join(out, "timings.json"), {**timings, "total": total})
    if spans:
        timeline.write(out, list(spans))
    return tables
