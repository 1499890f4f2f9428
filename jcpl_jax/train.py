"""The `train` command line: parse, call the API (`api.train_sweep`), print.

    python -m jcpl_jax.train --env pendulum --method jcpl --seeds 10
    python -m jcpl_jax.train --resume runs/pendulum-jcpl-seed0
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from typing import Sequence

from jcpl_jax import api, cli, files
from jcpl_jax.config import add_arguments, from_arguments, OneLineParser, RunConfig
from jcpl_jax.measures import nonfinite, zero_shot
from jcpl_jax.running import sweep as sweep_lib
from jcpl_jax.running import folder_lock, guard, parallel, restore, run_folder
from jcpl_jax.running.programs import validate


PROG = "python -m jcpl_jax.train"


def resume_command(folder: str) -> str:
    return f"{PROG} --resume {folder}"


def default_out(config: RunConfig) -> str:
    return config.out or os.path.join("runs", f"{config.env}-{config.method}-seed{config.seed}")


def _parser() -> OneLineParser:
    parser = OneLineParser(
        prog=PROG,
        description="Train SAC with one of the paper's context methods on a contextual env; "
                    "every default reproduces the paper.")
    add_arguments(parser, RunConfig)
    cli.add_launch_arguments(parser)
    cli.add_logging_arguments(parser)
    group = parser.add_argument_group("run control", "not part of the experiment's config")
    group.add_argument("--checkpoint-every", type=int, default=5000, dest="checkpoint_every",
                       help="env steps between checkpoints (0: after the warm-up and at the end only) "
                            "(default: %(default)s)")
    group.add_argument("--resume", default=None, metavar="DIR",
                       help="continue the run in DIR from its latest checkpoint; flags given must match its config")
    group.add_argument("--overwrite", action="store_true",
                       help="if the output folder holds a run, move it aside (to <out>.replaced-<time>) and start "
                            "afresh; without it such a folder is refused")
    group.add_argument("--stop-on-divergence", action="store_true", dest="stop_on_divergence",
                       help="stop (exit status 4, last checkpoint kept) when a run's Q leaves the bound its rewards "
                            "allow; by default diverged runs are flagged in the progress line and summary.json "
                            "and go on")
    group.add_argument("--nonfinite", default="stop", choices=nonfinite.MODES, dest="nonfinite",
                       help="when a run's losses, returns or parameters go NaN/Inf: stop (exit status 3, last good "
                            "checkpoint kept) or record it in summary.json and train the other seeds on "
                            "(default: %(default)s)")
    return parser


def _explicit_flags(parser: OneLineParser, argv: Sequence[str] | None) -> set[str]:
    """The config fields set on the command line (not left at their defaults)."""
    quiet = OneLineParser(prog=parser.prog, argument_default=argparse.SUPPRESS, add_help=False)
    for action in parser._actions:
        if not action.option_strings or action.dest == "help":
            continue
        if action.nargs == 0:  # a switch such as --distributed
            quiet.add_argument(*action.option_strings, dest=action.dest, action="store_true",
                               default=argparse.SUPPRESS)
        else:
            quiet.add_argument(*action.option_strings, dest=action.dest, nargs=action.nargs, type=action.type,
                               choices=action.choices, default=argparse.SUPPRESS)
    return set(vars(quiet.parse_known_args(argv)[0]))


def config_of(parser: OneLineParser, ns: argparse.Namespace, argv: Sequence[str] | None) -> RunConfig:
    """The run's config; with --resume the saved one, and flags given must agree with it."""
    if ns.checkpoint_every < 0:
        parser.error(f"--checkpoint-every must be >= 0, got {ns.checkpoint_every}")
    config = from_arguments(RunConfig, ns)
    if ns.resume is not None:
        try:
            saved, _, _ = restore.read_run(ns.resume)
        except (FileNotFoundError, ValueError) as err:
            parser.error(f"cannot resume: {err}")
        given = _explicit_flags(parser, argv) - {"resume", "checkpoint_every"}
        new, old = config.to_dict(), saved.to_dict()
        flat = lambda d: {**{k: v for k, v in d.items() if not isinstance(v, dict)},
                          **{k: v for sub in d.values() if isinstance(sub, dict) for k, v in sub.items()}}
        new, old = flat(new), flat(old)
        differ = sorted(k for k in given if k in new and json.dumps(new[k]) != json.dumps(old[k]) and k != "out")
        if differ:
            parser.error("cannot resume " + ns.resume + " with a different config: " + ", ".join(
                f"{k} (saved {old[k]!r}, given {new[k]!r})" for k in differ))
        config = dataclasses.replace(saved, out=ns.resume)
    try:
        validate(config)
    except ValueError as err:
        parser.error(str(err))
    return config


def main(argv: Sequence[str] | None = None) -> int:
    with guard.RunGuard(resume=resume_command, prog=PROG) as g:  # signals are handled from here on
        parser = _parser()
        ns = parser.parse_args(argv)
        cli.launch(ns, parser)  # before anything asks JAX for its devices
        if ns.resume is not None and ns.overwrite:
            parser.error("--resume continues a run and --overwrite replaces it: give one of them")
        config = config_of(parser, ns, argv)
        out = ns.resume or default_out(config)
        if ns.resume is not None and run_folder.get_status(out) == "finished":
            print(f"{PROG}: {out} has already finished; nothing to resume", file=sys.stderr)
            return cli.EXIT_OK
        seeds = list(range(config.seed, config.seed + config.seeds))
        try:
            if files.writes_enabled():
                os.makedirs(out, exist_ok=True)
                files.check_writable(out)
            cli.make_logger(ns, None, [], [], config)  # an unusable --wandb fails here, before anything runs
        except OSError as err:
            return cli.fail(PROG, f"cannot write the run folder {out}: {err.strerror or err}", cli.EXIT_USAGE)
        except ValueError as err:
            parser.error(str(err))
        try:
            api.train_sweep(config, [config.method], seeds, out=out, checkpoint_every=ns.checkpoint_every,
                                     resume=ns.resume is not None, overwrite=ns.overwrite,
                                     stop_on_divergence=ns.stop_on_divergence,
                                     nonfinite_mode=ns.nonfinite,
                                     logger=lambda: cli.make_logger(ns, out, [config.method] * len(seeds), seeds,
                                                                    config))
        except (guard.Interrupted, sweep_lib.NonFiniteError, sweep_lib.DivergedError) as err:
            return cli.stopped(PROG, err, f"resume with: {resume_command(out)}")
        except (api.RunFolderExists, folder_lock.FolderBusy) as err:
            return cli.fail(PROG, str(err), cli.EXIT_USAGE)
        except OSError as err:
            return cli.fail(PROG, f"writing results to {out} failed: {err.strerror or err}", cli.EXIT_FAILED)
        except ValueError as err:
            return cli.fail(PROG, f"cannot resume: {err}", cli.EXIT_USAGE)
        except Exception as err:
            if parallel.is_distributed():
                return cli.lost_peer(PROG, err)
            raise
        g.set_phase("done")
        parallel.finish()
    summary = files.read_json(os.path.join(out, "summary.json")) if files.writes_enabled() else None
    if summary is not None:
        bad = summary.get("nonfinite", [])
        print(zero_shot.summary_line(out), file=sys.stderr)
        if os.path.exists(os.path.join(out, "scores.npz")):
            print(zero_shot.table(out))
        else:
            print(f"zero-shot: not evaluated (--eval-episodes 0); results in {out}; evaluate them with: "
                  f"python -m jcpl_jax.evaluate {out}")
        if bad:
            print(f"warning: non-finite values in {len(bad)} of {config.seeds} run(s), left out of the mean: "
                  + ", ".join(f"seed {d['seed']} by env step {d['env_step']}" for d in bad), file=sys.stderr)
        if summary["diverged"]:
            print(f"warning: Q diverged in {len(summary['diverged'])} of {config.seeds} run(s): "
                  + ", ".join(f"seed {d['seed']} from env step {d['env_step']}" for d in summary["diverged"]),
                  file=sys.stderr)
    return cli.EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
