"""Draws Ant's zero-shot forward velocity per eval mass (mean over agents, 95% CI) from results on disk (PNG + PDF under <env>/figures/); classic envs have none."""

import os
import sys

import _cli

from jcpl_jax.measures import report

if __name__ == "__main__":
    args = _cli.parse(__doc__)
    for env in args.envs:
        paths = report.make_figures(os.path.join(args.results, env), names=["velocity"])
        for path in paths:
            print(path)
        if not paths:
            print(f"{env}: no forward velocity to draw (an Ant measure)", file=sys.stderr)
