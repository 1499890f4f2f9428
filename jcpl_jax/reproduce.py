"""The paper's whole experimental grid: references, every method, evaluation, measures, figures.

    python -m jcpl_jax.reproduce --envs pendulum cartpole --seeds 10 --steps 30000
    python experiments/reproduce.py ...     (the same)

Per env, into <out>/<env>/:
1. `random` reference: uniform random actions on C_eval       -> references/random.npz
2. one sweep of every method x seed, as ONE compiled program (the method is traced data)
   and its zero-shot evaluation                                -> train/ (+ references/default.npz)
3. measures (IQM + CIs, profiles, AUC, random-forest MSE), the paper's tables 1, 2, 4 and the
   figures                                                     -> summary.json, tables.md, figures/
and <out>/summary.md with every env's tables. Finished parts are read from disk and skipped
(their config must match), unless --force. A per-stage timing breakdown is printed at the end.
"""

from __future__ import annotations

import json
import os
import sys
import time

from jcpl_jax import analysis, envs, methods, references, report, results, train
from jcpl_jax import evaluate as evaluate_lib
from jcpl_jax import sweep as sweep_lib
from jcpl_jax.checkpoint import Checkpointer
from jcpl_jax.config import OneLineParser, RunConfig, add_arguments, from_arguments

DEFAULT_METHODS = ("hidden", "explicit", "predictive", "jcpl", "default")
ABLATIONS = {  # flag value -> extra method labels trained in the same sweep
    "encoder-grad": ("jcpl-both", "jcpl-actor", "jcpl-policy"),
    "predictive-variant": ("predictive-concurrent", "predictive-code"),
    "explicit-context": ("explicit-normalised",),
}


def parse(argv):
    p = OneLineParser(prog="python -m jcpl_jax.reproduce", description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=list(envs.PAPER_ENVS), help="environments (default: %(default)s)")
    p.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS),
                   help="method labels; must include default (default: %(default)s)")
    p.add_argument("--ablations", nargs="*", default=[], choices=sorted(ABLATIONS),
                   help="add the variants of these options to every sweep")
    p.add_argument("--seeds", type=int, default=10, help="seeds per method (default: %(default)s)")
    p.add_argument("--episodes", type=int, default=20, help="eval episodes per eval context (default: %(default)s)")
    p.add_argument("--out", default="results", help="results root (default: %(default)s)")
    p.add_argument("--force", action="store_true", help="recompute parts already on disk")
    p.add_argument("--bootstrap-reps", type=int, default=2000, help="bootstrap replications (default: %(default)s)")
    p.add_argument("--distributed", action="store_true",
                   help="join a multi-host job (jax.distributed) and spread every sweep over all hosts' devices")
    p.add_argument("--latent-protocol", default="episode-end", choices=analysis.LATENT_PROTOCOLS,
                   help="Table 4: episode-end (the latent at each eval episode's end, 5-fold CV) or authors "
                        "(20 per-step latents of one episode per context, 5 random 80/20 splits) (default: %(default)s)")
    p.add_argument("--stop-on-divergence", action="store_true",
                   help="stop when a run's Q leaves the bound its rewards allow (default: flag it and go on)")
    p.add_argument("--checkpoint-every", type=int, default=10000,
                   help="env steps between checkpoints of each sweep (default: %(default)s)")
    add_arguments(p, RunConfig, exclude=("env", "method", "seeds", "seed", "out", "eval_episodes"))
    args = p.parse_args(argv)
    if args.checkpoint_every < 0:
        p.error(f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
    for name in ("seeds", "episodes", "bootstrap_reps"):
        if getattr(args, name) <= 0:
            p.error(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    labels = list(dict.fromkeys(list(args.methods) + [l for a in args.ablations for l in ABLATIONS[a]]))
    if "default" not in labels:
        p.error("--methods must include default: its scores normalise every other method's")
    configs = {}
    for env in args.envs:
        config = from_arguments(RunConfig, args, env=env, method="jcpl", seeds=args.seeds, seed=0, out="",
                                eval_episodes=args.episodes)
        try:
            train.validate(config)
            for label in labels:
                methods.parse_label(label)
        except ValueError as err:
            p.error(str(err))
        configs[env] = config
    try:
        os.makedirs(args.out, exist_ok=True)
        results.check_writable(args.out)
    except OSError as err:
        p.error(f"cannot write --out {args.out}: {err.strerror or err}")
    return args, labels, configs


def _same_config(run_dir: str, config: RunConfig, labels: list[str], seeds: list[int]) -> str | None:
    """None if the run folder was made with this config and runs; else what differs."""
    saved = results.read_json(os.path.join(run_dir, "config.json"))
    old = RunConfig.from_dict(saved["config"]).to_dict()
    new = config.to_dict()
    same = lambda a, b: json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)  # NaN-safe
    diff = [k for k in new if not same(old.get(k), new[k])]
    if saved["labels"] != labels or saved["seeds"] != seeds:
        diff.append("runs (methods x seeds)")
    return ", ".join(diff) or None


def run_env(env: str, config: RunConfig, labels: list[str], args, timings: dict) -> dict:
    env_dir = os.path.join(args.out, env)
    seeds = list(range(args.seeds))
    os.makedirs(env_dir, exist_ok=True)

    t0 = time.perf_counter()
    rand_dir = os.path.join(env_dir, "random")
    if args.force or not os.path.exists(references.path(env_dir, "random")):
        os.makedirs(rand_dir, exist_ok=True)
        evaluation = evaluate_lib.evaluate_random(env, seeds, args.episodes, config.ant_mass)
        evaluate_lib.write_scores(rand_dir, env, evaluation, ["random"] * len(seeds), seeds, args.episodes, None,
                                  config.ant_mass)
        references.save(env_dir, "random", os.path.join(rand_dir, "scores.npz"))
    timings[f"{env}: random reference"] = time.perf_counter() - t0

    train_dir = os.path.join(env_dir, "train")
    trainer = train.Trainer(config)  # method traced: one program for every method of the sweep
    sweep = sweep_lib.for_trainer(config, labels, seeds, trainer)
    status = results.get_status(train_dir)
    if status is not None and not args.force:
        differs = _same_config(train_dir, config, sweep.labels, sweep.seeds)
        if differs:
            raise SystemExit(f"python -m jcpl_jax.reproduce: {train_dir} was made with another config ({differs}); "
                             f"pass --force to redo it, or choose another --out")
    if args.force or status != "finished":
        # an unfinished sweep of the same config continues from its latest checkpoint
        resume = status in ("running", "failed") and not args.force
        if resume:
            results.set_status(train_dir, "running")
        else:
            results.prepare_run_dir(train_dir, config, sweep.labels, sweep.seeds)
        checkpointer = Checkpointer(os.path.join(train_dir, "checkpoint"))
        start = None
        if resume and checkpointer.latest_step() is not None:
            start = sweep_lib.restore_checkpoint(trainer, sweep, checkpointer)
        try:
            result = sweep_lib.run_sweep(trainer, sweep, checkpointer=checkpointer,
                                         checkpoint_every=args.checkpoint_every, start=start,
                                         stop_on_divergence=args.stop_on_divergence)
        except BaseException as err:
            results.set_status(train_dir, "failed", f"{type(err).__name__}: {err}")
            if isinstance(err, (sweep_lib.Interrupted, sweep_lib.NonFiniteError, sweep_lib.DivergedError)):
                raise SystemExit(f"python -m jcpl_jax.reproduce: {env}: {err}; run the same command again to resume")
            raise
        results.write_training(train_dir, config, sweep, result)
        timings[f"{env}: compile (train)"] = result.timings.get("compile_warmup", 0) + result.timings["compile_learn"]
        timings[f"{env}: train"] = result.timings.get("warmup", 0) + result.timings["learn"]
        timings[f"{env}: checkpoints"] = result.timings["checkpoint"]
        t0 = time.perf_counter()
        evaluation = evaluate_lib.evaluate_sweep(trainer, result.state, sweep, args.episodes)
        evaluate_lib.write_scores(train_dir, env, evaluation, sweep.labels, sweep.seeds, args.episodes, config.steps,
                                  config.ant_mass)
        results.add_evaluation(train_dir, evaluation)
        results.set_status(train_dir, "finished")
        timings[f"{env}: evaluate (compile included)"] = time.perf_counter() - t0
    from jcpl_jax import parallel

    if not parallel.is_writer():  # multi-host: process 0 writes the references, measures and figures
        return {}
    is_default = [l == "default" for l in sweep.labels]
    references.save(env_dir, "default", os.path.join(train_dir, "scores.npz"), rows=is_default)

    t0 = time.perf_counter()
    summary = report.env_report(env_dir, reps=args.bootstrap_reps, latent_protocol=args.latent_protocol)
    timings[f"{env}: measures + figures"] = time.perf_counter() - t0
    return summary


def main(argv=None) -> int:
    from jcpl_jax import parallel

    if "--distributed" in (sys.argv[1:] if argv is None else argv):
        parallel.initialize()  # before anything asks JAX for its devices
    args, labels, configs = parse(argv)
    if not parallel.is_writer():
        results.disable_writes()
    start = time.perf_counter()
    timings: dict[str, float] = {}
    summaries = [run_env(env, configs[env], labels, args, timings) for env in args.envs]
    if not parallel.is_writer():
        return 0
    tables = report.tables(summaries)
    results.atomic_write(os.path.join(args.out, "summary.md"), (tables + "\n").encode())
    total = time.perf_counter() - start
    print("\n" + tables + "\n")
    print("stage timings (s):")
    for stage, seconds in timings.items():
        print(f"  {stage:<40s} {seconds:8.1f}")
    print(f"  {'total wall time':<40s} {total:8.1f}")
    results.write_json(os.path.join(args.out, "timings.json"), {**timings, "total": total})
    return 0


if __name__ == "__main__":
    sys.exit(main())
