"""Pools seed groups of one experiment (`reproduce --first-seed`) into one results folder and
computes its measures, tables and figures there:

    python experiments/merge_groups.py --out results/ant300k/pooled results/ant300k/groups/g*
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from jcpl_jax.running import groups  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("groups", nargs="+", help="group folders, each written by one reproduce --first-seed run")
    p.add_argument("--out", required=True, help="the pooled results folder")
    p.add_argument("--envs", nargs="*", default=None, help="envs to pool (default: every env all groups hold)")
    p.add_argument("--bootstrap-reps", type=int, default=2000)
    p.add_argument("--jobs", type=int, default=1, help="processes for the measures' forests and bootstraps")
    args = p.parse_args(argv)
    try:
        summaries = groups.merge(args.groups, args.out, args.envs, args.bootstrap_reps, jobs=args.jobs)
    except ValueError as err:
        p.error(str(err))
    for s in summaries:
        print(f"{s['env']}: {sum(s['seeds'].values())} agents pooled from {len(args.groups)} groups -> "
              f"{os.path.join(args.out, s['env'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
