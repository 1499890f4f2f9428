"""Both notebooks run top to bottom, the quickstart on a tiny budget and the paper's figures over a
copy of the committed grid (`results/paper`, all four envs); the committed copies carry no outputs."""

import os
import shutil

import nbformat
import pytest

from jcpl_jax.measures import report

# the quickstart trains 4 runs of 1500 steps: their programs compile at XLA's level 1 (tests/conftest.py)
pytestmark = pytest.mark.optimised

HERE = os.path.dirname(__file__)
NOTEBOOKS = os.path.join(HERE, "..", "notebooks")
# the quickstart's sweep is the README's API snippet's (tests/test_readme.py), and the kernel
# shares the test run's compilation cache, so whichever runs second loads the other's programs
TINY = {"JCPL_NOTEBOOK_STEPS": "1500", "JCPL_NOTEBOOK_SEEDS": "2", "JCPL_NOTEBOOK_EPISODES": "2",
        "JCPL_NOTEBOOK_HIDDEN": "32,32", "JCPL_NOTEBOOK_BATCH": "64"}
GRID = os.path.join(HERE, "..", "results", "paper")
NAMES = sorted(f for f in os.listdir(NOTEBOOKS) if f.endswith(".ipynb"))


def test_both_notebooks_exist():
    assert NAMES == ["01_quickstart.ipynb", "02_paper_figures.ipynb"]


@pytest.mark.parametrize("name", NAMES)
def test_committed_notebook_has_no_outputs(name):
    nb = nbformat.read(os.path.join(NOTEBOOKS, name), as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{name}: strip outputs before committing"


@pytest.mark.parametrize("name", NAMES)
def test_notebook_executes(name, tmp_path, monkeypatch):
    import nbclient

    if name.startswith("02"):
        shutil.copytree(GRID, tmp_path / "grid")  # the notebook redraws each env's figures into its folder
    for k, v in {**TINY, "JCPL_NOTEBOOK_FIGURES": str(tmp_path / "figures"), "JCPL_RESULTS": str(tmp_path / "grid"),
                 "JAX_COMPILATION_CACHE_DIR": os.environ["JCPL_COMPILE_CACHE"],
                 "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}.items():
        monkeypatch.setenv(k, v)
    nb = nbformat.read(os.path.join(NOTEBOOKS, name), as_version=4)
    client = nbclient.NotebookClient(nb, timeout=900, kernel_name="python3",
                                     resources={"metadata": {"path": NOTEBOOKS}})
    client.execute()  # raises CellExecutionError on any failing cell
    images = [o for c in nb.cells for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert len(images) >= 4, f"{name} drew {len(images)} figures"
    if name.startswith("01"):
        assert sorted(os.listdir(tmp_path / "figures")) == ["quickstart_latents.png", "quickstart_violins.png"]
    else:
        text = "".join(o.get("text", "") for c in nb.cells for o in c.get("outputs", []))
        assert "environments: ['cartpole', 'pendulum', 'mountaincar', 'ant']" in text, text[-2000:]
        # every figure of every env, but the forward velocity (Ant's alone), the interventions (the
        # committed grid was evaluated without them) and the two heatmaps (one context feature each)
        assert len(images) == 4 * (len(report.FIGURES) - 3) - 3, f"{name} drew {len(images)} figures"
