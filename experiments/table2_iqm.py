"""Prints the paper's IQM of normalised scores with CIs (Table 2) from results on disk, as Markdown:
the paper's CIs (seeds x episodes as runs), then seed-level ones (trained agents as runs)."""

import _cli

from jcpl_jax.measures import report

if __name__ == "__main__":
    args = _cli.parse(__doc__)
    summaries = _cli.summaries(args)
    print("\n\n".join(report.table2(summaries, key=k) for k in report.TABLE2_KINDS))
