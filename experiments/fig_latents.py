"""Draws the 2-D latents coloured by context of each env from results on disk (PNG + PDF under <env>/figures/)."""

import os

import _cli

from jcpl_jax.measures import report

if __name__ == "__main__":
    args = _cli.parse(__doc__)
    for env in args.envs:
        for path in report.make_figures(os.path.join(args.results, env), names=["latents"]):
            print(path)
