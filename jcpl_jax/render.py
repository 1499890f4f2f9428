"""The `render` command line: watch a trained policy at any context (Algorithm 2, as evaluated).

    python -m jcpl_jax.render RUN_DIR --method jcpl --seed 0 --context 50 --out ant.gif
    python -m jcpl_jax.render RUN_DIR --method jcpl --seed 0 --compare 1 50 100 --out masses.png
    python -m jcpl_jax.render RUN_DIR --context 0.5 --out page.html    # Ant: brax's viewer, no OpenGL

On a headless machine MuJoCo's renderer (Ant) uses EGL: MUJOCO_GL defaults to egl here, and with
no GPU Mesa's surfaceless platform; `--out page.html` needs no OpenGL at all.
"""

from __future__ import annotations

import os
import sys
from typing import Sequence

# before MuJoCo is imported (by brax, by the Ant): headless rendering through EGL
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("EGL_PLATFORM", "surfaceless")

import numpy as np  # noqa: E402

from jcpl_jax import api, cli, envs  # noqa: E402
from jcpl_jax.config import OneLineParser  # noqa: E402
from jcpl_jax.contexts import format_context  # noqa: E402
from jcpl_jax.measures import frames as rendering  # noqa: E402
from jcpl_jax.running import guard, restore  # noqa: E402

PROG = "python -m jcpl_jax.render"


def _parser() -> OneLineParser:
    p = OneLineParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("run_dir", help="a run folder written by `python -m jcpl_jax.train` (or a grid's <env>/train)")
    p.add_argument("--method", default=None, help="the run's method label (default: the folder's only one)")
    p.add_argument("--seed", type=int, default=None, help="the run's seed (default: the folder's only one)")
    p.add_argument("--context", type=float, nargs="+", default=None, metavar="C",
                   help="the context to act in, inside C_eval or not: its value, or d values for a run of d "
                        "context features (default: the env's default)")
    p.add_argument("--compare", type=float, nargs="+", default=None, metavar="C",
                   help="one clip per context, side by side (instead of --context); d values each for d features")
    p.add_argument("--episodes", type=int, default=1, help="episodes, one file each (default: %(default)s)")
    p.add_argument("--out", default=None,
                   help=f"output file, by extension: {', '.join(rendering.FORMATS)} (default: <run>/render.gif)")
    p.add_argument("--frames", type=int, default=200, help="at most this many frames, evenly spaced (default: %(default)s)")
    p.add_argument("--fps", type=int, default=20, help="frames per second of a GIF or MP4 (default: %(default)s)")
    p.add_argument("--key", type=int, default=0, help="seed of the episodes' randomness (default: %(default)s)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    import jax

    with guard.RunGuard():
        parser = _parser()
        args = parser.parse_args(argv)
        if args.episodes <= 0 or args.frames <= 1:
            parser.error("--episodes must be positive and --frames above 1")
        try:
            config, _, _ = restore.read_run(args.run_dir)
            env = envs.from_config(config)
            given = args.compare or args.context or list(np.ravel(env.contexts.default))
            d = max(1, env.contexts.dim)
            if len(given) % d or (args.compare is None and len(given) != d):
                parser.error(f"{'--compare' if args.compare else '--context'} takes {d} value(s) per context "
                             f"({env.contexts.feature}), got {len(given)}")
            contexts = list(env.contexts.validate(given, "--context" if args.compare is None else "--compare"))
            policy = api.load_policy(args.run_dir, method=args.method, seed=args.seed)
        except (FileNotFoundError, ValueError) as err:
            parser.error(str(err))
        out = args.out or os.path.join(args.run_dir, "render.gif")
        try:  # before any episode is rolled out
            rendering.check_out(out)
        except ValueError as err:
            parser.error(str(err))
        except OSError as err:
            return cli.fail(PROG, f"cannot write {out}: {err.strerror or err}", cli.EXIT_USAGE)
        written = []
        for e in range(args.episodes):
            episode_key = jax.random.fold_in(jax.random.PRNGKey(args.key), e)
            # a key per context value, so a context's clip is the same alone or anywhere in --compare
            clips = [rendering.episode_clip(policy, env, c, rendering.context_key(episode_key, c), args.frames)
                     for c in contexts]
            path = out if args.episodes == 1 else "{0}-{2}{1}".format(*os.path.splitext(out), e)
            try:
                written.append(rendering.write(path, clips, fps=args.fps))
            except ValueError as err:
                return cli.fail(PROG, str(err), cli.EXIT_USAGE)
            except OSError as err:
                return cli.fail(PROG, f"cannot write {path}: {err.strerror or err}", cli.EXIT_FAILED)
            for c in clips:
                print(f"{env.name} {policy.label} seed {policy.seed} at {env.contexts.feature} = "
                      f"{format_context(c.context)}: "
                      f"return {c.episode_return:.1f}", file=sys.stderr)
    print("wrote " + ", ".join(written), file=sys.stderr)
    return cli.EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
