"""Prints the paper's area under the training curve (Table 1) from results on disk, as Markdown."""

import _cli

from jcpl_jax.measures import report

if __name__ == "__main__":
    args = _cli.parse(__doc__)
    print(report.table1(_cli.summaries(args)))
