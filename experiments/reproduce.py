"""The paper's whole grid: `python experiments/reproduce.py ...` is `python -m jcpl_jax.reproduce ...`
(see jcpl_jax/reproduce.py for the stages and flags)."""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from jcpl_jax.reproduce import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
