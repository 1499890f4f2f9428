"""The runs axis of a sweep laid over devices: every local device, or every host's with
`jax.distributed`.

Runs (seeds x methods) never talk to each other, so the programs are `shard_map`s of the vmapped
per-run functions over a one-axis `Mesh("runs")`: each device trains its own slice of runs,
with no collective inside the programs. The runs axis must divide by the device count; sweeps
are padded with copies of their last run (`sweep.make_sweep(..., multiple_of=...)`) whose results
are dropped before anything is written.

Several processes (`--distributed`): `initialize` joins the job from `--coordinator HOST:PORT
--num-processes N --process-id I`, each falling back to JAX_COORDINATOR_ADDRESS,
JAX_NUM_PROCESSES, JAX_PROCESS_ID, and with none of them set to JAX's cluster auto-detection
(SLURM, Open MPI). On the CPU the processes' collectives go through gloo. Every process then runs
the same command; inputs are built identically on each and placed with
`make_array_from_callback`, host reads gather across processes (`process_allgather`), per-device
queries ask this process's own devices, and only process 0 writes files. A process that dies is
noticed by the others' coordination-service heartbeat (`peer_timeout`): their collectives fail and
the command ends with a `failed:` status naming the lost process.
"""

from __future__ import annotations

import os
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

AXIS = "runs"


PEER_TIMEOUT_S = 20  # seconds without a heartbeat after which the job counts a process as lost (default)
LEAVE_S = 30  # seconds process 0 waits at the end for the others to leave the job
BARRIER_MS = 30 * 60 * 1000  # how long a barrier waits (a peer lost meanwhile: the guard stops it sooner)
_BARRIERS = [0]  # barriers this process has passed: every process passes the same ones in order

_ENV = {"coordinator": "JAX_COORDINATOR_ADDRESS", "num_processes": "JAX_NUM_PROCESSES", "process_id": "JAX_PROCESS_ID"}


def peer_timeout() -> int:
    """Seconds without a heartbeat after which the job counts a process as lost (JAX's coordination
    service), and that the guard then leaves the main thread to notice it by itself: JCPL_PEER_TIMEOUT_S,
    else `PEER_TIMEOUT_S`. Shorter notices a dead peer sooner, at the risk of counting one lost that
    only stalled (a host under swap, a long host-side pause) for that long."""
    value = os.environ.get("JCPL_PEER_TIMEOUT_S", "") or str(PEER_TIMEOUT_S)
    if not (value.isdigit() and int(value) >= 1):
        raise ValueError(f"JCPL_PEER_TIMEOUT_S must be a whole number of seconds >= 1, got {value!r}")
    return int(value)


def launch_settings(coordinator: str | None = None, num_processes: int | None = None,
                    process_id: int | None = None) -> dict | None:
    """The job's settings from the flags, else the environment; None when neither gives any (the
    cluster auto-detection's turn). Raises ValueError naming a missing or inconsistent setting."""
    given = {"coordinator": coordinator, "num_processes": num_processes, "process_id": process_id}
    for name, var in _ENV.items():
        if given[name] is None and os.environ.get(var):
            value = os.environ[var]
            if name != "coordinator":
                try:
                    value = int(value)
                except ValueError:
                    raise ValueError(f"{var} must be an integer, got {value!r}") from None
            given[name] = value
    if all(v is None for v in given.values()):
        return None
    missing = [f"--{n.replace('_', '-')} (or {_ENV[n]})" for n, v in given.items() if v is None]
    if missing:
        raise ValueError(f"--distributed needs {', '.join(missing)} as well")
    host, _, port = str(given["coordinator"]).rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"--coordinator must be HOST:PORT, got {given['coordinator']!r}")
    if given["num_processes"] < 1:
        raise ValueError(f"--num-processes must be positive, got {given['num_processes']}")
    if not 0 <= given["process_id"] < given["num_processes"]:
        raise ValueError(f"--process-id must be in 0..{given['num_processes'] - 1}, got {given['process_id']}")
    return given


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> None:
    """Joins the job of several processes (see the module docstring); ValueError names what is wrong."""
    settings = launch_settings(coordinator, num_processes, process_id)
    timeout = peer_timeout()
    # gloo carries the CPU backend's collectives between processes (harmless on GPUs, which use NCCL)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    # a lost process must not make JAX abort the others from its error poller: their next collective
    # fails instead, and the command ends with a status naming the lost process (`describe_failure`)
    jax.config.update("jax_enable_recoverability", True)
    try:
        if settings is None:
            jax.distributed.initialize(heartbeat_timeout_seconds=timeout)
        else:
            jax.distributed.initialize(settings["coordinator"], settings["num_processes"], settings["process_id"],
                                       heartbeat_timeout_seconds=timeout)
    except (ValueError, RuntimeError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        if settings is None:
            raise ValueError("--distributed found no cluster to join (no SLURM or Open MPI job): give "
                             "--coordinator HOST:PORT --num-processes N --process-id I") from None
        raise ValueError(f"--distributed could not join {settings['coordinator']} as process "
                         f"{settings['process_id']} of {settings['num_processes']}: {first}") from None


def _client():
    """JAX's client of the coordination service (None outside a job of several processes)."""
    from jax._src import distributed

    return distributed.global_state.client


def lost_processes() -> list[int] | None:
    """The processes of the job the coordination service no longer sees (None: unknown, or not in a
    job). Safe from any thread at any time: it never initialises JAX's backends."""
    from jax._src import distributed

    client, count = _client(), distributed.global_state.num_processes
    if client is None or not count:
        return None
    try:
        live = client.get_live_nodes(list(range(count)))
    except Exception:
        return None
    return sorted(set(range(count)) - set(live))


def lost_message(lost: list[int] | None, detail: str) -> str:
    """`lost process 1 of the 2-process job (detail)`: the first words of a lost peer's status."""
    from jax._src import distributed

    who = f"process {', '.join(map(str, lost))}" if lost else "a process"
    return f"lost {who} of the {distributed.global_state.num_processes}-process job ({detail})"


def describe_failure(err: BaseException) -> str:
    """One line for a run folder's status: for an error of a job of several processes whose peer
    went away, which process was lost; otherwise the error itself."""
    first = (str(err).strip().splitlines() or [""])[0]
    text = f"{type(err).__name__}: {first}"
    if jax.process_count() == 1 or not any(w in first for w in ("Gloo", "Connection reset", "peer", "UNAVAILABLE",
                                                              "DEADLINE", "heartbeat")):
        return text
    return lost_message(lost_processes(), text)


def is_distributed() -> bool:
    return jax.process_count() > 1


def joined() -> bool:
    """Whether this process joined a job of several processes (`initialize`). Safe from any thread
    at any time: it never initialises JAX's backends."""
    return _client() is not None


_LEAVING = [False]


def leaving() -> bool:
    """Whether this process is leaving the job (`finish`)."""
    return _LEAVING[0]


def finish() -> None:
    """The end of a command in a job of several processes: every process waits for the others,
    then leaves the job, so that process 0 (which hosts the coordination service) is not gone
    while another still talks to it."""
    if not is_distributed():
        return
    _LEAVING[0] = True  # peers that go from here on are not lost (`guard`'s check of lost peers)
    multihost_utils.sync_global_devices("jcpl_jax: done")
    client = _client()
    if client is not None:
        client.wait_at_barrier("jcpl_jax: leaving", 60_000)  # milliseconds
        if jax.process_index() == 0:
            # with recoverable tasks JAX's own shutdown barrier does not wait for the others, and a
            # process whose disconnect finds the service gone aborts: process 0 leaves last
            others, deadline = list(range(1, jax.process_count())), time.monotonic() + LEAVE_S
            while lost_processes() not in (others, None) and time.monotonic() < deadline:
                time.sleep(0.05)
    jax.distributed.shutdown()


def barrier(name: str) -> None:
    """In a job of several processes, waits until every process reaches it (the coordination
    service's barrier, no program to compile); nothing in one process. Where every process reads
    a run folder that process 0 then writes, a barrier between the reads and the first write makes
    every process judge the folder as it was: a process that read it after process 0 had begun to
    write found a run there and refused to train into it."""
    client = _client()
    if client is None or not is_distributed():
        return
    _BARRIERS[0] += 1
    client.wait_at_barrier(f"jcpl_jax: {name} #{_BARRIERS[0]}", BARRIER_MS)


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

    def grow(self, tree, extra: int):
        """`tree` (leading axis = runs) with `extra` copies of its first run appended, on this axis's
        devices, as one compiled program. Op by op, each leaf's slice, repeat and concatenate would
        each be a program of its own over the job's devices; independent ones may run in different
        orders in different processes, and their collectives then wait on each other forever (a
        2-process grid hung there, both processes inside one leaf's ops)."""
        def fn(tree):
            return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[:1], extra, 0)]), tree)
        if self.mesh is None:
            return jax.jit(fn)(tree)
        return jax.jit(fn, out_shardings=NamedSharding(self.mesh, P(AXIS)))(tree)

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
