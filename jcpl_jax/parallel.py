"""The runs axis of a sweep laid over devices: every local device, or every host's with
`jax.distributed`.

Runs (seeds x methods) never talk to each other, so the programs are `shard_map`s of the vmapped
per-run functions over a one-axis `Mesh("runs")`: each device trains its own slice of runs,
with no collective inside the programs. The runs axis must divide by the device count; sweeps
are padded with copies of their last run (`sweep.make_sweep(..., multiple_of=...)`) whose results
are dropped before anything is written.

Multi-host (`--distributed`): `initialize()` calls `jax.distributed.initialize()`, which reads
the standard variables (JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID) or detects
SLURM / Open MPI / TPU pods by itself. Every process then runs the same command; inputs are
built identically on each and placed with `make_array_from_callback`, host reads gather across
processes, and only process 0 writes files.
"""

from __future__ import annotations

from typing import Callable, Sequence

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

AXIS = "runs"


def initialize() -> None:
    """Joins the multi-host job described by the environment (see the module docstring)."""
    jax.distributed.initialize()


def is_writer() -> bool:
    """Whether this process writes files (process 0 of a multi-host job; always, on one host)."""
    return jax.process_index() == 0


class RunsAxis:
    """How a sweep's runs are spread: over `devices` (default: every device of the job)."""

    def __init__(self, devices: Sequence[jax.Device] | None = None):
        self.devices = list(jax.devices() if devices is None else devices)
        self.mesh = Mesh(np.asarray(self.devices), (AXIS,)) if len(self.devices) > 1 else None

    @property
    def size(self) -> int:
        return len(self.devices)

    def map(self, fn: Callable, batched: Sequence[bool]) -> Callable:
        """vmap of `fn` over the arguments marked `batched`, sharded over the runs axis."""
        mapped = jax.vmap(fn, in_axes=tuple(0 if b else None for b in batched))
        if self.mesh is None:
            return mapped
        specs = tuple(P(AXIS) if b else P() for b in batched)
        # check_vma=False: the per-run programs hold no collectives, so there is nothing for the
        # varying-axes check to protect, and it rejects the zeros of a skipped `lax.cond` branch.
        return jax.shard_map(mapped, mesh=self.mesh, in_specs=specs, out_specs=P(AXIS), check_vma=False)

    def put(self, tree):
        """Places host arrays (leading axis = runs, identical on every process) onto the mesh."""
        if self.mesh is None:
            return tree
        sharding = NamedSharding(self.mesh, P(AXIS))

        def place(x):
            x = np.asarray(x)
            return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])
        return jax.tree.map(place, tree)

    def abstract(self, tree):
        """Shapes of a runs-axis tree with this axis's sharding (for restoring checkpoints onto it)."""
        if self.mesh is None:
            return tree
        sharding = NamedSharding(self.mesh, P(AXIS))
        return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sharding), tree)

    def host(self, tree):
        """Every run's values as numpy arrays, on every process."""
        if self.mesh is None or jax.process_count() == 1:
            return jax.tree.map(np.asarray, tree)
        return multihost_utils.process_allgather(tree, tiled=True)
