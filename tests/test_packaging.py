"""`python -m build` makes a wheel and an sdist that install into a fresh venv and run the command line."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

import jcpl_jax

ROOT = os.path.join(os.path.dirname(__file__), "..")
SITE_PACKAGES = [p for p in sys.path if os.path.basename(p) in ("site-packages", "dist-packages")]


@pytest.mark.slow
def test_wheel_and_sdist_install_and_run(tmp_path):
    dist = tmp_path / "dist"
    build = subprocess.run([sys.executable, "-m", "build", "--outdir", str(dist), ROOT], capture_output=True,
                           text=True, timeout=600)
    assert build.returncode == 0, build.stdout[-2000:] + build.stderr[-2000:]
    wheel, = dist.glob("*.whl")
    sdist, = dist.glob("*.tar.gz")
    assert wheel.name == f"jcpl_jax-{jcpl_jax.__version__}-py3-none-any.whl"  # the version's one place
    for artefact in (wheel, sdist):
        venv = tmp_path / f"venv-{artefact.suffix}"
        # a fresh venv that borrows this interpreter's (large) dependencies, so nothing is downloaded
        # twice: `--system-site-packages` alone would reach the base Python's, not this venv's, so a
        # .pth names this interpreter's site-packages folders (never the checkout, which an editable
        # install puts on sys.path too); it gets no pip of its own: this interpreter's pip installs into it
        subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
        python = venv / "bin" / "python"
        purelib = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                 capture_output=True, text=True, check=True, timeout=60).stdout.strip()
        (Path(purelib) / "borrowed.pth").write_text("\n".join(SITE_PACKAGES) + "\n")
        install = subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps",
                                  str(artefact)], capture_output=True, text=True, timeout=600)
        assert install.returncode == 0, install.stderr[-2000:]
        run = subprocess.run([str(python), "-m", "jcpl_jax.train", "--help"], capture_output=True, text=True,
                             timeout=300, cwd=str(tmp_path))  # not the checkout: the installed package
        assert run.returncode == 0 and "--ant-mass" in run.stdout, run.stderr[-2000:]
        where = subprocess.run([str(python), "-c", "import jcpl_jax; print(jcpl_jax.__file__, jcpl_jax.__version__)"],
                               capture_output=True, text=True, timeout=120, cwd=str(tmp_path)).stdout
        assert str(venv) in where and jcpl_jax.__version__ in where
