"""Frames of a policy's episode at a given context, and the files they become.

- The classic envs are drawn with matplotlib (the cart and pole, the pendulum to one scale across
  the panels of a comparison,
  the car on its hill), so they render anywhere.
- Ant: MuJoCo's offscreen renderer (`mujoco.Renderer`, the model at the episode's torso mass) for
  GIF / MP4 / PNG, through EGL on a headless machine (`MUJOCO_GL=egl`, with Mesa's surfaceless
  platform where there is no GPU); where no OpenGL backend can be had, `--out page.html` writes
  brax's HTML viewer instead, which needs none.

`write` picks the format from the file name: `.gif` (Pillow), `.mp4` (ffmpeg, when installed),
`.png` (a strip of frames), `.html` (Ant: brax's viewer). Every frame is titled with env, method,
seed, context and return; `compare` puts one clip per context side by side.
"""

from __future__ import annotations

import dataclasses
import os
import shutil

import numpy as np

from jcpl_jax.contexts import format_context

FORMATS = (".gif", ".mp4", ".png", ".html")


@dataclasses.dataclass
class Clip:
    """One episode to show: what it was and the physics of each frame (host arrays)."""

    env: object  # the ContextualEnv
    label: str
    seed: int
    context: float | tuple[float, ...]  # a vector's values for several context features
    episode_return: float
    physics: object  # pytree, leading axis = frames (before the first step, then after each)


def episode_clip(policy, env, context: float, key, max_frames: int | None = None) -> Clip:
    """Rolls out one evaluation episode of `policy` (Algorithm 2) at `context`, keeping its states."""
    import jax

    ep = jax.jit(lambda p, c, k: p.episode(env, c, k, record_states=True))(policy, context, key)
    n = int(ep.length) + 1  # the reset state and every step the episode lived
    physics = jax.tree.map(lambda x: np.asarray(x)[:n], ep.physics)
    if max_frames and n > max_frames:
        keep = np.unique(np.linspace(0, n - 1, max_frames).round().astype(int))
        physics = jax.tree.map(lambda x: x[keep], physics)
    value = float(context) if np.ndim(context) == 0 else tuple(float(v) for v in np.ravel(context))
    return Clip(env, policy.label, policy.seed, value, float(ep.episode_return), physics)


def _frames(clip: Clip) -> int:
    import jax

    return int(jax.tree.leaves(clip.physics)[0].shape[0])


# ---- drawing one frame ------------------------------------------------------------------------------

def reach(clips: list[Clip]) -> float:
    """The half-width (m) of every pendulum panel of a comparison: its longest pole's, and at least
    the default length's, with a fifth to spare, so that lengths compare by eye across panels (1.2
    without a pendulum)."""
    poles = [c for c in clips if c.env.name == "pendulum" and c.env.contexts.feature == "l"]  # l is the context
    return 1.2 * max([poles[0].env.contexts.default if poles else 1.0, *(c.context for c in poles)])


def _note(ax, text: str) -> None:
    ax.text(0.02, 0.02, text, transform=ax.transAxes, fontsize=7, color="0.2", va="bottom")


def _feature_note(clip: Clip) -> str:
    """The context written out, for a run that varies a feature other than the paper's."""
    cs = clip.env.contexts
    if cs.dim:
        return f"{cs.feature} = {format_context(clip.context)}" + (f" ({cs.unit})" if cs.unit.strip("; ") else "")
    return f"{cs.feature} = {clip.context:g}{' ' + cs.unit if cs.unit else ''} ({cs.description})"


def _draw_classic(ax, clip: Clip, t: int, half_width: float = 1.2) -> None:
    """One frame of a classic env, its context drawn to scale where it is a length (the pendulum,
    on the comparison's common `half_width` with a 1 m bar) and written where it is not (CartPole's
    time step; MountainCar's power, also as an arrow to the scale of C_eval's largest power)."""
    from matplotlib.patches import FancyArrow, Rectangle

    x = np.asarray(clip.physics)[t]
    name, cs = clip.env.name, clip.env.contexts
    ax.set_aspect("equal")
    ax.axis("off")
    if name == "cartpole":
        pos, theta = x[0], x[2]
        ax.set_xlim(-2.6, 2.6)
        ax.set_ylim(-0.4, 1.4)
        ax.plot([-2.4, 2.4], [0, 0], color="0.5", lw=1)
        ax.add_patch(Rectangle((pos - 0.25, -0.1), 0.5, 0.2, color="#1f77b4"))
        ax.plot([pos, pos + np.sin(theta)], [0.1, 0.1 + np.cos(theta)], color="#d62728", lw=4)  # 2 x half-length
        _note(ax, f"time step tau = {clip.context:g} s ({clip.context / cs.default:.2g} x the default's)"
              if cs.feature == "tau" else _feature_note(clip))
    elif name == "pendulum":
        theta, l = x[0], (clip.context if cs.feature == "l" else 1.0)  # 1.0: the pole's own length
        ax.set_xlim(-half_width, half_width)
        ax.set_ylim(-half_width, half_width)
        ax.plot([0, l * np.sin(theta)], [0, l * np.cos(theta)], color="#d62728", lw=4,
                solid_capstyle="round")  # theta = 0 is upright
        ax.plot([0], [0], "ko", ms=4)
        bar = 10.0 ** np.floor(np.log10(half_width))  # a round length under the panel's half-width
        ax.plot([half_width - 0.05 * half_width - bar, half_width - 0.05 * half_width], [-0.92 * half_width] * 2,
                color="0.2", lw=2)
        ax.text(half_width * 0.95 - bar / 2, -0.88 * half_width, f"{bar:g} m", fontsize=7, ha="center")
        _note(ax, f"pole length l = {l:g} m" if cs.feature == "l" else _feature_note(clip))
    elif name == "mountaincar":
        xs = np.linspace(-1.2, 0.6, 200)
        ax.set_xlim(-1.25, 0.65)
        ax.set_ylim(-1.2, 1.2)
        ax.plot(xs, np.sin(3 * xs), color="0.4")
        ax.plot([0.5, 0.5], [np.sin(1.5), np.sin(1.5) + 0.2], color="#2ca02c", lw=2)  # CARL's goal
        ax.plot([x[0]], [np.sin(3 * x[0])], "s", color="#1f77b4", ms=10)
        # the engine's push, to the scale of C_eval's strongest (negative: the engine is reversed)
        length = 0.8 * clip.context / max(abs(v) for v in cs.eval) if cs.feature == "power" else 0.0
        if length:
            ax.add_patch(FancyArrow(-0.3, 0.95, length, 0, width=0.03, head_width=0.09,
                                    head_length=min(0.08, abs(length)), color="#ff7f0e", length_includes_head=True))
        _note(ax, f"engine power = {clip.context:g} (arrow: to C_eval's largest, {max(abs(v) for v in cs.eval):g})"
              if cs.feature == "power" else _feature_note(clip))
    else:
        raise ValueError(f"no drawing for env {name!r}")


def _mjx(env) -> bool:
    """Whether `env` is one of brax's MJX bodies (envs.mjx), drawn by MuJoCo's renderer."""
    from jcpl_jax.envs.mjx import MJXBody

    return isinstance(env, MJXBody)


class _MujocoFrames:
    """MuJoCo's offscreen renderer for an MJX body, with the model at the clip's torso mass."""

    def __init__(self, clip: Clip, height: int, width: int):
        import mujoco

        env = clip.env
        model = env._brax.sys.mj_model
        mass = env.contexts.feature == "mass_torso"  # another feature leaves the drawn model as it is
        if not mass:
            import copy

            model = copy.deepcopy(model)
        elif env.physics_uses_context and env.mass == "relative":
            from jcpl_jax.envs.mjx import scaled_mj_model

            model = scaled_mj_model(model, env.torso_index, clip.context / env.contexts.default)
        elif env.physics_uses_context:
            import copy

            model = copy.deepcopy(model)
            model.body_mass[env.torso_index] = clip.context
        else:
            import copy

            model = copy.deepcopy(model)
        # the torso coloured by its mass: pale at the lightest of C_eval, dark at the heaviest
        if mass:
            model.geom_rgba[model.geom_bodyid == env.torso_index] = torso_colour(clip.context, env.contexts)
        self.model, self.data = model, mujoco.MjData(model)
        self.renderer = mujoco.Renderer(model, height, width)
        self.camera = "track" if any(model.camera(i).name == "track" for i in range(model.ncam)) else -1
        self.clip = clip

    def frame(self, t: int) -> np.ndarray:
        import mujoco

        self.data.qpos[:] = np.asarray(self.clip.physics.qpos)[t]
        self.data.qvel[:] = np.asarray(self.clip.physics.qvel)[t]
        mujoco.mj_forward(self.model, self.data)
        self.renderer.update_scene(self.data, camera=self.camera)
        return self.renderer.render()

    def close(self):
        self.renderer.close()


def torso_colour(context: float, cs) -> np.ndarray:
    """RGBA of the Ant's torso at mass context `context`: matplotlib's viridis over C_eval's range
    on a log scale (the masses span two decades), so a heavier torso reads darker."""
    import matplotlib

    lo, hi = np.log(min(cs.eval)), np.log(max(cs.eval))
    where = float(np.clip((np.log(context) - lo) / max(hi - lo, 1e-9), 0.0, 1.0))
    return np.asarray(matplotlib.colormaps["viridis_r"](where), np.float32)


def gl_problem() -> str | None:
    """None if MuJoCo's offscreen renderer works here; else why not (one line)."""
    try:
        import mujoco

        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
        r = mujoco.Renderer(model, 16, 16)
        r.update_scene(mujoco.MjData(model))
        r.render()
        r.close()
        return None
    except Exception as err:  # a missing library, no display, no EGL device
        return f"MUJOCO_GL={os.environ.get('MUJOCO_GL', '(unset)')}: {type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"


def _title(clip: Clip) -> str:
    cs = clip.env.contexts
    return (f"{clip.env.name} | {clip.label} seed {clip.seed} | {cs.feature} = {format_context(clip.context)} | "
            f"return {clip.episode_return:.1f}")


def render_frames(clips: list[Clip], height: int = 240, width: int = 320) -> list[np.ndarray]:
    """RGB frames (H, W, 3) uint8, the clips side by side, each panel titled; clips of different
    lengths hold their last frame."""
    import matplotlib.pyplot as plt

    n = max(_frames(c) for c in clips)
    half_width = reach(clips)
    ant = [_MujocoFrames(c, height, width) if _mjx(c.env) else None for c in clips]
    fig, axes = plt.subplots(1, len(clips), figsize=(3.4 * len(clips), 3.2), squeeze=False)
    out = []
    try:
        for t in range(n):
            for ax, clip, mj in zip(axes[0], clips, ant):
                ax.clear()
                k = min(t, _frames(clip) - 1)
                if mj is None:
                    _draw_classic(ax, clip, k, half_width)
                else:
                    ax.imshow(mj.frame(k))
                    ax.axis("off")
                ax.set_title(_title(clip).replace(" | ", "\n", 1), fontsize=7)
            fig.canvas.draw()
            out.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    finally:
        plt.close(fig)
        for mj in ant:
            if mj is not None:
                mj.close()
    return out


def context_key(key, context):
    """The episode key of one context: `key` folded with the context's float32 bits, each value's
    in turn for a vector (not its position in a comparison)."""
    import jax

    for value in np.ravel(np.asarray(context, np.float32)):
        key = jax.random.fold_in(key, int(value.view(np.uint32)))
    return key


def check_out(path: str) -> None:
    """Raises ValueError for an unknown format, OSError where `path`'s folder cannot be written."""
    from jcpl_jax import files

    if os.path.splitext(path)[1].lower() not in FORMATS:
        raise ValueError(f"--out must end in one of {', '.join(FORMATS)}, got {path!r}")
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    files.check_writable(folder)


def write(path: str, clips: list[Clip], fps: int = 20, strip: int = 5) -> str:
    """Writes the clips to `path` (format by its extension, see the module docstring)."""
    ext = os.path.splitext(path)[1].lower()
    check_out(path)
    if ext == ".html":
        return _write_html(path, clips)
    if any(_mjx(c.env) for c in clips):
        problem = gl_problem()
        if problem is not None:
            raise ValueError(f"no OpenGL backend for MuJoCo's renderer ({problem}); set MUJOCO_GL=egl or osmesa, "
                             f"or write brax's HTML viewer, which needs none: --out page.html")
    frames = render_frames(clips)
    from PIL import Image

    if ext == ".png":
        picks = np.unique(np.linspace(0, len(frames) - 1, strip).round().astype(int))
        Image.fromarray(np.concatenate([frames[i] for i in picks], 0)).save(path)
    elif ext == ".gif":
        images = [Image.fromarray(f) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    else:
        if shutil.which("ffmpeg") is None:
            raise ValueError("writing .mp4 needs ffmpeg on the PATH; write a .gif instead")
        import matplotlib.animation as animation
        import matplotlib.pyplot as plt

        fig = plt.figure(figsize=(frames[0].shape[1] / 100, frames[0].shape[0] / 100), dpi=100)
        im = plt.figimage(frames[0])
        writer = animation.FFMpegWriter(fps=fps)
        with writer.saving(fig, path, dpi=100):
            for f in frames:
                im.set_data(f)
                writer.grab_frame()
        plt.close(fig)
    return path


def _write_html(path: str, clips: list[Clip]) -> str:
    """brax's HTML viewer, one per clip (MJX bodies only), in one page."""
    import jax
    from brax.io import html

    if not all(_mjx(c.env) for c in clips):
        raise ValueError("--out page.html is brax's viewer, for the MJX bodies; write a .gif or .png for the classic envs")
    parts = []
    for c in clips:
        sys_ = c.env.model(c.context)
        states = [jax.tree.map(lambda x: x[t], c.physics) for t in range(_frames(c))]
        parts.append(f"<h3>{_title(c)}</h3>\n" + html.render(sys_, states, height=360, colab=False))
    with open(path, "w") as f:
        f.write("<!doctype html><meta charset='utf-8'>\n" + "\n<hr>\n".join(parts))
    return path
