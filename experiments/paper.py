"""The paper's tables and figures, and our claims and interventions tables, from results on disk:

    python experiments/paper.py table1 --results results/paper          # AUC (Markdown on stdout)
    python experiments/paper.py table2 --results results/paper          # IQM with both CIs, raw too
    python experiments/paper.py table4 --results results/paper [--latent-protocol authors [--pendulum-targets cartpole]]
    python experiments/paper.py claims --results results/paper          # every claim: difference CI, verdict
    python experiments/paper.py claims --results results/paper --replicates results/paper-h200   # + their verdicts
    python experiments/paper.py interventions --results results/paper   # own - swapped per method
    python experiments/paper.py violins --results results/paper         # a figure: PNG + PDF under <env>/figures/

Figures: violins, iqm, profiles, learning_curves, losses, latents, velocity (Ant), interventions.
`--pendulum-targets cartpole` reproduces the authors' Table 4 script, which lists CartPole's tau
values as Pendulum's eval contexts.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from jcpl_jax import envs, files  # noqa: E402
from jcpl_jax.measures import analysis, claims, interventions, report, tables  # noqa: E402

TABLES = ("table1", "table2", "table4", "claims", "interventions")
NAMES = TABLES + tuple(f"figure:{n}" for n in report.FIGURES)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog="\n".join(__doc__.splitlines()[1:]),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("name", choices=TABLES + tuple(report.FIGURES), help="a table or a figure")
    p.add_argument("--results", default="results", help="results root written by reproduce (default: %(default)s)")
    p.add_argument("--envs", nargs="+", default=None, help="environments (default: every env folder found)")
    p.add_argument("--latent-protocol", choices=analysis.LATENT_PROTOCOLS, default=None,
                   help="table4: recompute under this protocol (default: the MSEs stored in summary.json)")
    p.add_argument("--replicates", nargs="+", default=(), metavar="RESULTS",
                   help="claims: other results roots of the same experiment, whose verdicts make a column")
    p.add_argument("--pendulum-targets", choices=("pendulum", "cartpole"), default="pendulum",
                   help="table4: whose eval contexts are Pendulum's targets (cartpole: the authors' script)")
    return p


def _envs(p, args) -> list[str]:
    found = args.envs or [e for e in envs.REGISTRY if os.path.exists(os.path.join(args.results, e, "summary.json"))]
    if not found:
        p.error(f"no results under {args.results}/: make them with `python -m jcpl_jax.reproduce --out {args.results}`")
    for env in found:
        if not os.path.exists(os.path.join(args.results, env, "summary.json")):
            p.error(f"no results for {env} under {args.results}/{env}: make them with "
                    f"`python -m jcpl_jax.reproduce --envs {env} --out {args.results}`")
    return found


def _table4(p, args, summaries) -> str:
    if args.latent_protocol is not None or args.pendulum_targets != "pendulum":
        protocol = args.latent_protocol or "episode-end"
        for s in summaries:
            d = report.load_env(os.path.join(args.results, s["env"]))
            targets = envs.make("cartpole").contexts.eval if (s["env"] == "pendulum" and
                                                             args.pendulum_targets == "cartpole") else None
            try:
                mse = report.latent_mses(d, protocol, targets)
            except ValueError as err:
                p.error(f"{s['env']}: {err}")
            s["latent_mse"] = {l: {"mean": float(m.mean()), "per_seed": m.tolist()} for l, m in mse.items()}
            s["latent_protocol"] = protocol
    note = "\n\n(Pendulum's targets: CartPole's eval tau values, as in the authors' script.)" \
        if args.pendulum_targets == "cartpole" else ""
    return tables.table4(summaries) + note


def main(argv=None) -> int:
    p = _parser()
    args = p.parse_args(argv)
    names = _envs(p, args)
    if args.name not in TABLES:
        for env in names:
            paths = report.make_figures(os.path.join(args.results, env), names=[args.name])
            for path in paths:
                print(path)
            if not paths:
                print(f"{env}: no {args.name} figure (it needs {'an Ant' if args.name == 'velocity' else 'a latent method'})",
                      file=sys.stderr)
        return 0
    summaries = [files.read_json(os.path.join(args.results, env, "summary.json")) for env in names]
    if args.name == "table1":
        print(tables.table1(summaries))
    elif args.name == "table2":
        print("\n\n".join(tables.table2(summaries, key=k) for k in tables.TABLE2_KINDS))
    elif args.name == "table4":
        print(_table4(p, args, summaries))
    elif args.name == "claims":
        def of(root):
            return [r for env in names if os.path.exists(os.path.join(root, env, "summary.json"))
                    for r in claims.env_claims(env, os.path.join(root, env))]
        print(claims.table(of(args.results), [of(root) for root in args.replicates]))
    else:
        print(interventions.table(summaries) or "no interventions in these results: run reproduce --interventions")
    return 0


if __name__ == "__main__":
    sys.exit(main())
