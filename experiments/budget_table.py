"""Two budgets side by side, per env and method: the seed-level IQM of normalised scores [95% CI],
the raw-return IQM and its interpolation / extrapolation parts, and the runs whose Q was flagged
(RESULTS.md's "10x the budget" tables).

    python experiments/budget_table.py --base results/paper --results results/budget10x --envs pendulum

Normalised scores are relative to each budget's own `default` agent: compare budgets on the raw columns.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from jcpl_jax import files  # noqa: E402


def _ci(v: list[float], digits: int) -> str:
    return f"{v[0]:.{digits}f} [{v[1]:.{digits}f}, {v[2]:.{digits}f}]"


def _columns(summary: dict, method: str, raw_ci: bool) -> list[str]:
    raw = summary["iqm_raw_seed"][method]
    flagged = f"{len(summary['diverged'][method])}/{summary['seeds'][method]}"
    return [_ci(summary["iqm_seed"][method]["all"], 3),
            _ci(raw["all"], 1) if raw_ci else f"{raw['all'][0]:.1f}",
            f"{raw['interpolation'][0]:.1f} / {raw['extrapolation'][0]:.1f}", flagged]


def table(base: list[dict], other: list[dict], base_name: str, other_name: str) -> str:
    head = ["normalised", "raw", "interp. / extrap."]
    lines = ["| env | method | " + " | ".join([f"{base_name}: {head[0]}", *head[1:],
                                               f"{other_name}: {head[0]}", *head[1:], "Q flagged"]) + " |",
             "| --- " * 9 + "|"]
    for b, o in zip(base, other):
        for method in o["iqm_seed"]:
            cells = _columns(b, method, raw_ci=False)[:3] + _columns(o, method, raw_ci=True)
            lines.append(f"| {o['env']} | {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", required=True, help="one budget's results root")
    p.add_argument("--base", default="results/paper", help="the other budget's results root (default: %(default)s)")
    p.add_argument("--envs", nargs="+", required=True, help="environments")
    p.add_argument("--names", nargs=2, default=("30k", "300k"), metavar=("BASE", "RESULTS"),
                   help="column headings of the two budgets (default: 30k 300k)")
    args = p.parse_args()
    loaded = {}
    for root in (args.base, args.results):
        for env in args.envs:
            path = os.path.join(root, env, "summary.json")
            if not os.path.exists(path):
                p.error(f"no results for {env} under {root}/{env}")
            loaded[root, env] = files.read_json(path)
    print(table([loaded[args.base, e] for e in args.envs], [loaded[args.results, e] for e in args.envs], *args.names))
    return 0


if __name__ == "__main__":
    sys.exit(main())
