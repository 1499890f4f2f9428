"""Does an executable that JAX's persistent cache served serialize whole on this backend?

`program_cache` stores only executables this process compiled itself: on the CPU (JAX 0.10.2,
2026-12-22) one that JAX's cache gave back serializes without its kernels, and the process that
loads it fails at dispatch ("Function wrapped_multiply not found"). The price: while JAX's cache
holds a program (after any jcpl_jax change that leaves the program's HLO as it was), the program
cache never gets it, and every process traces and lowers it again. If a GPU backend serializes such
an executable whole, `program_cache.get` could store it there.

Three fresh processes over one temporary cache: compile (JAX's cache written), compile again
(served by JAX's cache) and serialize, then load the bytes and run them against the first result.
    python experiments/serialize_check.py          (prints one line: the backend and the verdict)
"""

import os
import subprocess
import sys
import tempfile

import numpy as np

STEP = r"""
import pickle, sys
import jax, jax.numpy as jnp, numpy as np
from jax.experimental import serialize_executable
folder, mode = sys.argv[1], sys.argv[2]
jax.config.update("jax_compilation_cache_dir", folder + "/cache")
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
def f(w, x):  # a few fusions of different kinds (dot, reductions, elementwise)
    for _ in range(3):
        x = jnp.tanh(x @ w) / jnp.sqrt(jnp.sum(x * x) + 1.0)
    return jnp.sum(x)
args = (np.full((64, 64), 0.01, np.float32), np.ones((8, 64), np.float32))
if mode == "load":
    with open(folder + "/exe.pkl", "rb") as file:
        compiled = serialize_executable.deserialize_and_load(*pickle.load(file))
else:
    compiled = jax.jit(f).lower(*args).compile()
    if mode == "serialize":
        with open(folder + "/exe.pkl", "wb") as file:
            pickle.dump(serialize_executable.serialize(compiled), file)
print(jax.default_backend(), repr(float(compiled(*args))))
"""


def main() -> None:
    with tempfile.TemporaryDirectory() as folder:
        out = {}
        for mode in ("compile", "serialize", "load"):
            run = subprocess.run([sys.executable, "-c", STEP, folder, mode], capture_output=True, text=True,
                                 env={**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2"})
            if run.returncode:
                last = (run.stderr.strip().splitlines() or ["(no output)"])[-1]
                print(f"{mode}: failed: {last}")
                out[mode] = None
                continue
            out[mode] = run.stdout.split()
        first, loaded = out.get("compile"), out.get("load")
        backend = first[0] if first else "?"
        whole = first is not None and loaded is not None and np.float32(first[1]) == np.float32(loaded[1])
        print(f"{backend}: an executable JAX's cache served "
              f"{'serializes whole (program_cache may store it)' if whole else 'does not load whole'}")


if __name__ == "__main__":
    main()
