"""The `reproduce` command line: the paper's whole experimental grid (`grid`), then its tables.

    python -m jcpl_jax.reproduce                                   # all four envs, 10 seeds, 5 methods
    python -m jcpl_jax.reproduce --envs pendulum cartpole --seeds 10 --steps 30000
    python experiments/reproduce.py ...     (the same)

Per env, into <out>/<env>/: train/ (the sweep of every method, its scores and latents),
references/ (random and default), summary.json, tables.md, figures/; and <out>/summary.md,
<out>/timings.json, <out>/timeline.{json,png} (what ran when, and beside what). Finished parts are skipped (their config must match, unless --force);
unfinished or stale ones continue from their checkpoints. A per-stage timing breakdown is
printed at the end.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from jcpl_jax import cli, envs, files
from jcpl_jax.config import add_arguments, from_arguments, OneLineParser, RunConfig
from jcpl_jax.algorithm import methods
from jcpl_jax.measures import analysis, nonfinite
from jcpl_jax.running import sweep as sweep_lib
from jcpl_jax.running import grid, guard, parallel, timeline
from jcpl_jax.running.programs import validate


PROG = "python -m jcpl_jax.reproduce"


def _parser() -> OneLineParser:
    p = OneLineParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=list(envs.PAPER_ENVS),
                   help=f"environments, of: {', '.join(envs.REGISTRY)} (default: %(default)s)")
    p.add_argument("--methods", nargs="+", default=list(grid.DEFAULT_METHODS),
                   help="method labels; must include default (default: %(default)s)")
    p.add_argument("--ablations", nargs="*", default=[], choices=sorted(methods.ABLATIONS),
                   help="add the variants of these options to every sweep")
    p.add_argument("--seeds", type=int, default=10, help="seeds per method (default: %(default)s)")
    p.add_argument("--first-seed", type=int, default=0,
                   help="the first seed: runs seeds FIRST .. FIRST + SEEDS - 1, a seed group whose folder is "
                        "complete on its own (`experiments/merge_groups.py` pools groups) (default: %(default)s)")
    p.add_argument("--episodes", type=int, default=20, help="eval episodes per eval context (default: %(default)s)")
    p.add_argument("--out", default="results", help="results root (default: %(default)s)")
    p.add_argument("--force", action="store_true",
                   help="redo parts already on disk; each env folder there is first moved aside whole to <env>.replaced-<time>")
    p.add_argument("--bootstrap-reps", type=int, default=2000, help="bootstrap replications (default: %(default)s)")
    p.add_argument("--latent-protocol", default="episode-end", choices=analysis.LATENT_PROTOCOLS,
                   help="Table 4: episode-end (the latent at each eval episode's end, 5-fold CV) or authors "
                        "(20 per-step latents of one episode per context, 5 random 80/20 splits) (default: %(default)s)")
    p.add_argument("--stop-on-divergence", action="store_true",
                   help="stop when a run's Q leaves the bound its rewards allow (default: flag it and go on)")
    p.add_argument("--nonfinite", default="record", choices=nonfinite.MODES,
                   help="when a run's losses, returns or parameters go NaN/Inf: record it (named in its env's "
                        "train/summary.json and tables; the measures leave it out) and train the others on, or "
                        "stop the grid (default: %(default)s)")
    p.add_argument("--checkpoint-every", type=int, default=10000,
                   help="env steps between checkpoints of each sweep (default: %(default)s)")
    p.add_argument("--interventions", action=argparse.BooleanOptionalAction, default=True,
                   help="evaluate every run again with its latent held at its own, the mirrored context's and "
                        "its mean latent (the latent-intervention measure; default: on)")
    p.add_argument("--workers", type=int, default=None,
                   help="processes for the measures and figures, overlapping the next env's training "
                        "(default: by the core count; 0 on two cores: inline)")
    add_arguments(p, RunConfig, exclude=("env", "method", "seeds", "seed", "out", "eval_episodes"))
    cli.add_launch_arguments(p)
    return p


def parse(parser: OneLineParser, args) -> tuple[grid.GridSettings, dict[str, RunConfig]]:
    if args.checkpoint_every < 0:
        parser.error(f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
    for name in ("seeds", "episodes", "bootstrap_reps"):
        if getattr(args, name) <= 0:
            parser.error(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if args.first_seed < 0:
        parser.error(f"--first-seed must be >= 0, got {args.first_seed}")
    labels = list(dict.fromkeys(list(args.methods) + [l for a in args.ablations for l in methods.ABLATIONS[a]]))
    if "default" not in labels:
        parser.error("--methods must include default: its scores normalise every other method's")
    configs = {}
    for env in args.envs:
        config = from_arguments(RunConfig, args, env=env, method="jcpl", seeds=args.seeds, seed=0, out="",
                                eval_episodes=args.episodes)
        try:
            validate(config)
            for label in labels:
                methods.parse_label(label)
        except ValueError as err:
            parser.error(str(err))
        configs[env] = config
    try:
        os.makedirs(args.out, exist_ok=True)
        files.check_writable(args.out)
    except OSError as err:
        parser.error(f"cannot write --out {args.out}: {err.strerror or err}")
    settings = grid.GridSettings(out=args.out, labels=tuple(labels), seeds=args.seeds, episodes=args.episodes,
                                 reps=args.bootstrap_reps, force=args.force, checkpoint_every=args.checkpoint_every,
                                 latent_protocol=args.latent_protocol, stop_on_divergence=args.stop_on_divergence,
                                 nonfinite_mode=args.nonfinite, interventions=args.interventions, first_seed=args.first_seed,
                                 workers=args.workers)
    return settings, configs


def main(argv=None) -> int:
    again = "run the same command again to resume"
    with guard.RunGuard(resume=lambda folder: PROG + " ... (the same command)", prog=PROG) as g:
        parser = _parser()
        args = parser.parse_args(argv)
        cli.launch(args, parser)  # before anything asks JAX for its devices
        settings, configs = parse(parser, args)
        start = time.perf_counter()
        try:
            summaries, timings = grid.run_grid(configs, settings, g)
        except grid.GridError as err:
            return cli.fail(PROG, str(err), cli.EXIT_USAGE)
        except (guard.Interrupted, sweep_lib.NonFiniteError, sweep_lib.DivergedError) as err:
            if isinstance(err, guard.Interrupted):
                g.mark_interrupted(err)
            return cli.stopped(PROG, err, again)
        except Exception as err:
            if parallel.is_distributed():
                return cli.lost_peer(PROG, err)
            raise
        if not parallel.is_writer():
            parallel.finish()
            return cli.EXIT_OK
        g.set_phase("writing files")
        total = time.perf_counter() - start
        tables = grid.write_overview(args.out, summaries, timings, total, timeline.since(start))
        parallel.finish()
    print("\n" + tables + "\n")
    for s in summaries:
        lost = {label: seeds for label, seeds in s.get("nonfinite", {}).items() if seeds}
        if lost:
            print(f"warning: {s['env']}: runs that went non-finite in training, left out of every measure: "
                  + "; ".join(f"{label} seed(s) {', '.join(map(str, seeds))}" for label, seeds in lost.items())
                  + f" (env steps in {os.path.join(args.out, s['env'], 'train', 'summary.json')})", file=sys.stderr)
    print("stage timings (s):")
    for stage, seconds in timings.items():
        print(f"  {stage:<46s} {seconds:8.1f}")
    print(f"  {'total wall time':<46s} {total:8.1f}")
    return cli.EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
