"""Writes RESULTS.md: our tables beside the paper's and a verdict per claim, from results on disk.

    python experiments/results_md.py --results results/paper --title "..." --command "..." > RESULTS.md
"""

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from jcpl_jax import envs, files  # noqa: E402
from jcpl_jax.measures import paper  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", required=True, help="a folder written by python -m jcpl_jax.reproduce")
    p.add_argument("--title", default="Reproduction", help="section title (say where and how it ran)")
    p.add_argument("--command", default="", help="the exact command that made the results")
    p.add_argument("--jcpl", default="jcpl", help="the label that stands for the paper's method in the claims "
                   "(e.g. jcpl-both, Algorithm 1 as printed, in an --ablations encoder-grad run)")
    args = p.parse_args()
    summaries = {e: files.read_json(os.path.join(args.results, e, "summary.json"))
                 for e in envs.REGISTRY if os.path.exists(os.path.join(args.results, e, "summary.json"))}
    if not summaries:
        sys.exit(f"no results under {args.results}: make them with python -m jcpl_jax.reproduce --out {args.results}")
    timings_path = os.path.join(args.results, "timings.json")
    timings = json.load(open(timings_path)) if os.path.exists(timings_path) else {}
    print(f"## {args.title}\n")
    if args.command:
        print(f"Command: `{args.command}`\n")
    if timings:
        stages = {k: v for k, v in timings.items() if k != "total" and isinstance(v, (int, float))}
        print(f"Wall time of the whole grid: {timings.get('total', float('nan')):.0f} s "
              f"(per stage: {', '.join(f'{k} {v:.0f} s' for k, v in stages.items())}).\n")
        if "note" in timings:
            print(f"Note on the timings: {timings['note']}\n")
    seeds = {e: max(s["seeds"].values()) for e, s in summaries.items()}
    print(f"Seeds per method: {seeds}; eval episodes per context: "
          f"{ {e: s['episodes'] for e, s in summaries.items()} }.\n")
    print(paper.compare(summaries, args.jcpl))
    ablations = paper.ablation_tables(summaries)
    if ablations:
        print("\n### Ablations\n\n" + ablations)
    return 0


if __name__ == "__main__":
    sys.exit(main())
