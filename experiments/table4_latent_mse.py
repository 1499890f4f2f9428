"""Prints the paper's random-forest MSE of the context from the latent (Table 4) from results on disk, as Markdown."""

import _cli

from jcpl_jax import report

if __name__ == "__main__":
    args = _cli.parse(__doc__)
    print(report.table4(_cli.summaries(args)))
