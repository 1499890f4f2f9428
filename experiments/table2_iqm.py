"""Prints the paper's IQM of normalised scores with CIs (Table 2) from results on disk, as Markdown."""

import _cli

from jcpl_jax import report

if __name__ == "__main__":
    args = _cli.parse(__doc__)
    print(report.table2(_cli.summaries(args)))
