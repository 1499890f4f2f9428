"""The `evaluate` command line: zero-shot evaluation (Algorithm 2) of a trained run, or the random reference.

    python -m jcpl_jax.evaluate RUN_DIR                 # re-evaluate a trained run from its checkpoint
    python -m jcpl_jax.evaluate --random --env pendulum --out DIR   # the `random` reference
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Sequence

from jcpl_jax import api, cli, envs, files
from jcpl_jax.config import OneLineParser
from jcpl_jax.measures import interventions as interventions_lib
from jcpl_jax.measures import report, zero_shot
from jcpl_jax.running import folder_lock, guard, parallel, restore, run_folder
from jcpl_jax.running.evaluate_runs import evaluate_random, write_scores


PROG = "python -m jcpl_jax.evaluate"


def _parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG,
                      description="Zero-shot evaluation (Algorithm 2) of a trained run, or the random reference.")
    p.add_argument("run_dir", nargs="?", help="a run folder written by `python -m jcpl_jax.train`")
    p.add_argument("--episodes", type=int, default=20, help="episodes per eval context (default: %(default)s)")
    p.add_argument("--interventions", action="store_true",
                   help="also evaluate each run with its latent held at its own, the mirrored context's and its "
                        "mean latent (does the policy use what the latent carries?)")
    p.add_argument("--random", action="store_true", help="evaluate the uniform random policy (the `random` reference)")
    p.add_argument("--env", default=None, help="environment, with --random")
    p.add_argument("--seeds", type=int, default=10, help="seeds of the random reference (default: %(default)s)")
    p.add_argument("--out", default=None, help="output folder of the random reference")
    p.add_argument("--ant-mass", default="relative", choices=envs.ANT_MASS_MODES,
                   help="Ant's torso-mass mode, with --random (default: %(default)s)")
    cli.add_launch_arguments(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    with guard.RunGuard(prog=PROG):  # signals are handled from here on
        try:
            code = _main(argv)
        except guard.Interrupted as err:
            print(f"{PROG}: {err}", file=sys.stderr)
            return 128 + err.signum
        except Exception as err:
            if parallel.is_distributed():
                return cli.lost_peer(PROG, err)
            raise
        parallel.finish()
        return code


def _main(argv: Sequence[str] | None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    cli.launch(args, parser)
    if args.episodes <= 0:
        parser.error(f"--episodes must be positive, got {args.episodes}")
    if args.random:
        if args.env not in envs.REGISTRY:
            parser.error(f"--random needs --env, one of: {', '.join(envs.REGISTRY)} (got {args.env!r})")
        if args.seeds <= 0:
            parser.error(f"--seeds must be positive, got {args.seeds}")
        out = args.out or os.path.join("runs", f"{args.env}-random")
        seeds = list(range(args.seeds))
        try:
            os.makedirs(out, exist_ok=True)
            files.check_writable(out)
        except OSError as err:
            parser.error(f"cannot write {out}: {err.strerror or err}")
        guard.set_phase("evaluation")
        evaluation = evaluate_random(args.env, seeds, args.episodes, args.ant_mass)
        guard.set_phase("writing files")
        write_scores(out, args.env, evaluation, ["random"] * len(seeds), seeds, args.episodes, None, args.ant_mass)
        print(zero_shot.table(out))
        return 0
    if args.run_dir is None:
        parser.error("give a RUN_DIR to re-evaluate, or --random --env ENV")
    if not os.path.isdir(args.run_dir):
        parser.error(f"{args.run_dir} is not a run folder (no such folder)")
    try:
        with folder_lock.held(args.run_dir):  # the scores are written into it: one writer at a time
            return _evaluate_run(args, parser)
    except folder_lock.FolderBusy as err:
        return cli.fail(PROG, str(err), cli.EXIT_USAGE)


def _evaluate_run(args, parser) -> int:
    try:
        config, labels, seeds = restore.read_run(args.run_dir)
        if run_folder.get_status(args.run_dir) != "finished":
            status = run_folder.describe_status(args.run_dir)
            then = "" if "resume with" in status else f"; resume it with: python -m jcpl_jax.train --resume {args.run_dir}"
            raise ValueError(f"{args.run_dir} has not finished training (status: {status}){then}")
        guard.set_phase("evaluation")
        if args.interventions:
            evaluation, held = api.evaluate_interventions(args.run_dir, args.episodes)
        else:
            evaluation, held = api.evaluate_sweep(args.run_dir, args.episodes), None
    except (FileNotFoundError, ValueError) as err:
        parser.error(str(err))
    guard.set_phase("writing files")
    try:
        files.drop_manifest(args.run_dir)
        write_scores(args.run_dir, config.env, evaluation, labels, seeds, args.episodes, config.steps,
                     config.ant_mass, interventions=held, contexts=envs.contexts_for(config))
        measured = report.run_interventions(args.run_dir) if held is not None and parallel.is_writer() else None
        files.write_manifest(args.run_dir)
    except OSError as err:
        parser.exit(1, f"{parser.prog}: error: cannot write scores into {args.run_dir}: {err.strerror or err}\n")
    if parallel.is_writer():
        print(zero_shot.table(args.run_dir))
    if measured is not None:
        print(interventions_lib.table([{"env": config.env, "interventions": measured}])
              or f"no run of {args.run_dir} has a latent: nothing to intervene on")
    return 0


if __name__ == "__main__":
    sys.exit(main())
