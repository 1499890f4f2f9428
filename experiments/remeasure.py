"""Recomputes every measure of finished results folders from the scores on disk (after a change to
the measures): each env's summary.json and tables.md, and the root's summary.md. Figures are kept
as they are (`--figures` redraws them too); nothing is trained or evaluated.

    python experiments/remeasure.py results/paper results/ant-controls
"""

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from jcpl_jax import envs, files  # noqa: E402
from jcpl_jax.measures import report, tables  # noqa: E402


def remeasure(root: str, figures: bool) -> list[str]:
    done = []
    for env in envs.REGISTRY:
        env_dir = os.path.join(root, env)
        path = os.path.join(env_dir, "summary.json")
        if not os.path.exists(path):
            continue
        old = files.read_json(path)
        new = report.env_report(env_dir, reps=old.get("bootstrap_reps", 2000), figures=figures,
                                latent_protocol=old.get("latent_protocol", "episode-end"), jobs=os.cpu_count() or 1)
        if not figures and "figures" in old:  # the same files, named from where they are now
            new["figures"] = [os.path.join(env_dir, "figures", os.path.basename(f)) for f in old["figures"]]
            files.write_json(path, new)
        done.append(new)
    if not done:
        sys.exit(f"no env summary under {root}: make one with python -m jcpl_jax.reproduce --out {root}")
    files.atomic_write(os.path.join(root, "summary.md"), (tables.tables(done) + "\n").encode())
    return [s["env"] for s in done]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("roots", nargs="+", help="results roots written by python -m jcpl_jax.reproduce")
    p.add_argument("--figures", action="store_true", help="redraw the figures too")
    args = p.parse_args()
    for root in args.roots:
        print(f"{root}: {', '.join(remeasure(root, args.figures))}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
