"""Every fenced Python block of README.md runs verbatim (in a fresh folder, blocks in order, one
namespace), so the README cannot drift from the API."""

import contextlib
import pathlib
import re

import numpy as np
import pytest

# the README's examples train and evaluate at length: their programs compile at XLA's level 1
# (tests/conftest.py)
pytestmark = pytest.mark.optimised

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```$", text, flags=re.S | re.M)


def test_the_readme_has_python_blocks_and_they_are_found():
    blocks = python_blocks(README.read_text())
    assert blocks and all("jcpl_jax" in b for b in blocks)
    assert python_blocks("x\n```python\na = 1\n```\n```bash\nls\n```\n```python\nb = 2\n```\n") == ["a = 1\n", "b = 2\n"]


def test_every_python_block_of_the_readme_runs_verbatim(tmp_path):
    namespace: dict = {}
    with contextlib.chdir(tmp_path):  # not monkeypatch's: a test that monkeypatches runs without the program cache
        for i, block in enumerate(python_blocks(README.read_text())):
            exec(compile(block, f"README.md python block {i}", "exec"), namespace)
    # what the API snippet promises, so that running it is not its only check
    config = namespace["config"]
    runs = 2 * 2  # two methods x two seeds
    assert np.asarray(namespace["result"].evaluation.returns).shape == (runs, 10, config.eval_episodes)
    assert np.asarray(namespace["action"]).shape == (namespace["env"].action_size,)
    assert (tmp_path / "runs" / "demo" / "scores.npz").is_file()
