"""Shared command line of the per-table and per-figure scripts: which results, which envs."""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from jcpl_jax import envs  # noqa: E402

from jcpl_jax import files


def parse(description: str, extra=None) -> argparse.Namespace:
    """The shared flags, plus those `extra(parser)` adds."""
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--results", default="results", help="results root written by reproduce.py (default: %(default)s)")
    p.add_argument("--envs", nargs="+", default=None, help="environments (default: every env folder found)")
    if extra is not None:
        extra(p)
    args = p.parse_args()
    if args.envs is None:
        found = [e for e in envs.PAPER_ENVS + ("ant-ignore-context",)
                 if os.path.exists(os.path.join(args.results, e, "summary.json"))]
        args.envs = found
    if not args.envs:
        sys.exit(f"no results under {args.results}/: make them with `python -m jcpl_jax.reproduce`")
    for env in args.envs:
        if not os.path.exists(os.path.join(args.results, env, "summary.json")):
            sys.exit(f"no results for {env} under {args.results}/{env}: make them with "
                     f"`python -m jcpl_jax.reproduce --envs {env} --out {args.results}`")
    return args


def summaries(args) -> list[dict]:
    return [files.read_json(os.path.join(args.results, env, "summary.json")) for env in args.envs]
