"""Rendering: a few frames of each env on the CPU, the Ant through MuJoCo's renderer (EGL) and brax's
HTML viewer, and the command line end to end."""

import functools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from jcpl_jax import envs
from jcpl_jax.config import EncoderConfig, SACConfig
from jcpl_jax.algorithm import agent as agent_lib
from jcpl_jax.algorithm import evaluation, methods
from jcpl_jax.measures import frames as rendering

ROOT = os.path.join(os.path.dirname(__file__), "..")
GL_ENV = {"MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl", "EGL_PLATFORM": "surfaceless"}


@functools.cache
def _ant_roll(frames: int):
    """The Ant's random rollout of `frames` states, one program for every mass (traced once)."""
    env = envs.make("ant")
    actions = jax.random.uniform(jax.random.PRNGKey(1), (frames - 1, env.action_size), minval=-1, maxval=1)

    @jax.jit
    def roll(c):
        s0 = env.reset(jax.random.PRNGKey(0), c)
        last, states = jax.lax.scan(lambda s, a: (env.step(s, a, c),) * 2, s0, actions)
        both = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), s0.physics, states.physics)
        return both, last.episode_return
    return env, roll


def random_clip(name: str, context: float, frames: int = 6) -> rendering.Clip:
    """A clip of the random policy (the `random` mode of the evaluation episode), cut to `frames`;
    the Ant's, a few steps of its own (a whole 1000-step MJX episode is slow on a CPU)."""
    if name == "ant":
        env, roll = _ant_roll(frames)
        physics, ret = roll(jnp.float32(context))
        return rendering.Clip(env, "random", 0, context, float(ret), jax.tree.map(np.asarray, physics))
    env = envs.make(name)
    agent = agent_lib.AgentDef.for_env(env, SACConfig(hidden_sizes=(8,)), EncoderConfig())
    method = methods.make_method("hidden", env.contexts)
    params = agent_lib.init(agent, jax.random.PRNGKey(0), method).params
    episode = jax.jit(evaluation.make_episode(env, agent, 4, method, record_states=True))
    out = episode(params, method, jnp.float32(context), jax.random.PRNGKey(1), True)
    physics = jax.tree.map(lambda x: np.asarray(x)[:frames], out[-1])
    return rendering.Clip(env, "random", 0, context, float(out[0]), physics)


@pytest.mark.parametrize("name, contexts", [("cartpole", [0.02, 0.12]), ("pendulum", [0.1, 4.64]),
                                            ("mountaincar", [-4.0, 6.0])])
def test_classic_envs_render_to_gif_and_png(tmp_path, name, contexts):
    clips = [random_clip(name, c) for c in contexts]
    frames = rendering.render_frames(clips)
    assert len(frames) == 6 and frames[0].ndim == 3 and frames[0].dtype == np.uint8
    assert frames[0].std() > 5 and not np.array_equal(frames[0], frames[-1])  # drawn, and it moves
    assert f"{envs.make(name).contexts.feature} = {contexts[1]:g}" in rendering._title(clips[1])
    gif = rendering.write(str(tmp_path / "clip.gif"), clips)
    with Image.open(gif) as im:
        assert im.n_frames == 6
    png = rendering.write(str(tmp_path / "strip.png"), clips, strip=3)
    with Image.open(png) as im:
        assert im.size[1] == 3 * frames[0].shape[0]  # three frames stacked
    with pytest.raises(ValueError, match="brax's viewer, for the MJX bodies"):
        rendering.write(str(tmp_path / "page.html"), clips)


def _red_pixels(panel: np.ndarray) -> int:
    """Pixels of the pole's red (#d62728) in an RGB panel."""
    return int(np.sum(np.all(np.abs(panel.astype(int) - [214, 39, 40]) < 30, axis=-1)))


def test_pendulum_panels_share_one_scale_so_the_pole_length_shows():
    """A comparison draws every pendulum on its longest pole's scale: the 0.5 m pole is a quarter
    of the 2 m one on screen, not the same size in axes scaled to each."""
    short, long = random_clip("pendulum", 0.5, 2), random_clip("pendulum", 2.0, 2)
    assert rendering.reach([short, long]) == pytest.approx(2.4) and rendering.reach([short]) == pytest.approx(1.2)
    frame = rendering.render_frames([short, long])[0]
    half = frame.shape[1] // 2
    ratio = _red_pixels(frame[:, :half]) / _red_pixels(frame[:, half:])
    assert 0.15 < ratio < 0.4, ratio  # 0.25 for the pole's length; its round caps add a little


def test_the_ant_torso_is_coloured_by_its_mass():
    cs = envs.make("ant").contexts
    light, default, heavy = (rendering.torso_colour(c, cs) for c in (min(cs.eval), cs.default, max(cs.eval)))
    luminance = lambda rgba: float(np.dot(rgba[:3], [0.299, 0.587, 0.114]))
    assert luminance(light) > luminance(default) > luminance(heavy)


def test_ant_html_viewer_needs_no_opengl(tmp_path):
    clips = [random_clip("ant", 1.0, 4), random_clip("ant", 100.0, 4)]
    page = rendering.write(str(tmp_path / "page.html"), clips)
    text = open(page).read()
    assert text.count("<h3>") == 2 and "mass_torso = 100" in text and "<script" in text


ANT_SCRIPT = r'''
import numpy as np, sys
sys.path.insert(0, "tests")
import conftest  # the worker's compilation cache, where the viewer test above left this clip's program
from jcpl_jax.measures import frames as rendering
problem = rendering.gl_problem()
if problem:
    print("NO-GL", problem); sys.exit(0)
from test_render import random_clip
light, heavy = random_clip("ant", 1.0, 4), random_clip("ant", 100.0, 4)  # the viewer test's program: a cache hit
frames = rendering.render_frames([light, heavy], height=120, width=160)
assert len(frames) == 4 and frames[0].std() > 5
rendering.write(sys.argv[1], [light, heavy])
print("OK", frames[0].shape)
'''


def test_ant_renders_through_mujoco_offscreen(tmp_path):
    out = tmp_path / "ant.gif"
    proc = subprocess.run([sys.executable, "-c", ANT_SCRIPT, str(out)], capture_output=True, text=True, timeout=600,
                          cwd=ROOT, env={**os.environ, **GL_ENV})
    assert proc.returncode == 0, proc.stderr[-3000:]
    if proc.stdout.startswith("NO-GL"):
        pytest.skip(f"no OpenGL backend for MuJoCo's renderer on this machine ({proc.stdout.strip()}); "
                    "the Ant's fallback, brax's HTML viewer, is tested above")
    with Image.open(out) as im:
        assert im.n_frames == 4


def test_render_command_line(tmp_path, capsys):
    from jcpl_jax import render as render_command
    from jcpl_jax import train

    run = tmp_path / "run"
    assert train.main(["--env", "pendulum", "--method", "jcpl", "--steps", "600", "--learning-starts", "200",
                       "--hidden-sizes", "16", "16", "--batch-size", "16", "--log-every", "100", "--eval-episodes", "1",
                       "--no-tensorboard", "--out", str(run)]) == 0  # test_bad_input's run: its programs
    capsys.readouterr()
    assert render_command.main([str(run), "--compare", "0.1", "1", "10", "--frames", "8",
                                "--out", str(tmp_path / "cmp.gif")]) == 0
    err = capsys.readouterr().err
    assert err.count("pendulum jcpl seed 0 at l = ") == 3
    with Image.open(tmp_path / "cmp.gif") as im:
        assert im.n_frames == 8 and im.size[0] > 2 * im.size[1]  # three panels side by side
    # a context's clip does not depend on its place in --compare: l = 1 alone as in the middle above
    assert render_command.main([str(run), "--context", "1", "--frames", "8", "--out", str(tmp_path / "one.gif")]) == 0
    alone = capsys.readouterr().err
    at_one = [line for line in err.splitlines() if "at l = 1:" in line]
    assert at_one and at_one[0] in alone, (at_one, alone[-500:])
    # bad input (what the command prints and returns before it renders anything)
    with pytest.raises(SystemExit) as bad:
        render_command.main([str(run), "--context", "-1"])
    err = capsys.readouterr().err
    assert bad.value.code == 2 and "must lie in (0.0, inf), got -1.0" in err and len(err.strip().splitlines()) == 1
    (tmp_path / "a-file").write_text("")  # a folder that cannot be made, even by root
    assert render_command.main([str(run), "--out", str(tmp_path / "a-file" / "x.gif")]) == 2
    err = capsys.readouterr().err
    assert "cannot write" in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
