"""Prints the paper's random-forest MSE of the context from the latent (Table 4) from results on disk,
as Markdown; with --latent-protocol it is recomputed from the latents on disk under that protocol.

    python experiments/table4_latent_mse.py --results results/paper
    python experiments/table4_latent_mse.py --results results/paper --latent-protocol authors
    python experiments/table4_latent_mse.py --results results/paper --latent-protocol authors --pendulum-targets cartpole

`--pendulum-targets cartpole` reproduces the authors' script, which lists CartPole's tau values
(0.002 ... 0.2) as Pendulum's eval contexts, so its forest predicts a number of CartPole's scale.
"""

import os
import sys

import _cli

from jcpl_jax import envs
from jcpl_jax.measures import analysis, report


def _extra(p):
    p.add_argument("--latent-protocol", choices=analysis.LATENT_PROTOCOLS, default=None,
                   help="recompute under this protocol (default: the MSEs stored in summary.json)")
    p.add_argument("--pendulum-targets", choices=("pendulum", "cartpole"), default="pendulum",
                   help="whose eval contexts are Pendulum's targets (cartpole: the authors' script)")


if __name__ == "__main__":
    args = _cli.parse(__doc__, _extra)
    summaries = _cli.summaries(args)
    if args.latent_protocol is not None or args.pendulum_targets != "pendulum":
        protocol = args.latent_protocol or "episode-end"
        for s in summaries:
            d = report.load_env(os.path.join(args.results, s["env"]))
            targets = envs.make("cartpole").contexts.eval if (s["env"] == "pendulum" and
                                                             args.pendulum_targets == "cartpole") else None
            try:
                mse = report.latent_mses(d, protocol, targets)
            except ValueError as err:
                sys.exit(f"table4_latent_mse.py: {s['env']}: {err}")
            s["latent_mse"] = {l: {"mean": float(m.mean()), "per_seed": m.tolist()} for l, m in mse.items()}
            s["latent_protocol"] = protocol
    print(report.table4(summaries))
    if args.pendulum_targets == "cartpole":
        print("\n(Pendulum's targets: CartPole's eval tau values, as in the authors' script.)")
