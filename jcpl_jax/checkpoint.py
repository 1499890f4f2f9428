"""Orbax checkpoints of a whole sweep: state, the metrics so far, and where it stands.

One checkpoint step = the number of learning iterations done. A checkpoint holds:
- `state`: the stacked `RunState` of every run (params, optimiser states, replay, env states, keys);
- `records`: the per-iteration metrics recorded so far (host arrays), so curves survive a resume
  (orbax reserves the item name `metrics` for its own use);
- `meta`: JSON (iterations done, labels, seeds).
Orbax writes each step to a temporary folder and renames it when complete, so a crash mid-save
leaves the previous checkpoint intact. Orbax cannot store zero-size arrays (MJX's `Data.act` of a
model without activations is (N, 0)); they are saved as one-element placeholders and rebuilt as
empty arrays of their abstract shape on restore.
"""

from __future__ import annotations

import contextlib
import logging
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from jcpl_jax import faults, results


def _is_empty(x) -> bool:
    return int(np.prod(x.shape)) == 0


def _encode(tree):
    """Zero-size leaves -> one-element placeholders (orbax refuses empty arrays)."""
    return jax.tree.map(lambda x: np.zeros((1,), x.dtype) if _is_empty(x) else x, tree)


def _encode_abstract(tree):
    one = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct((1,), s.dtype, sharding=one) if _is_empty(s) else s, tree)


def _decode(restored, abstract):
    return jax.tree.map(lambda r, s: jnp.zeros(s.shape, s.dtype) if _is_empty(s) else r, restored, abstract)


@contextlib.contextmanager
def _quiet_orbax():
    """Orbax logs (through absl) every unreadable file it meets; callers report errors themselves."""
    logger = logging.getLogger("absl")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


def remove_incomplete(directory: str) -> list[str]:
    """Deletes the temporary folders of checkpoints whose write never finished; returns their names."""
    import shutil

    if not os.path.isdir(directory):
        return []
    gone = sorted(n for n in os.listdir(directory) if ".orbax-checkpoint-tmp" in n)
    for name in gone:
        shutil.rmtree(os.path.join(directory, name), ignore_errors=True)
    return gone


class Checkpointer:
    def __init__(self, directory: str, max_to_keep: int = 2):
        self.directory = os.path.abspath(directory)
        with _quiet_orbax():
            self._manager = ocp.CheckpointManager(
            self.directory,
                options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
                item_handlers={"state": ocp.StandardCheckpointHandler(),
                               "records": ocp.StandardCheckpointHandler(),
                               "meta": ocp.JsonCheckpointHandler()},
            )

    def save(self, step: int, state, metrics, meta: dict[str, Any], wait: bool = True) -> None:
        """Saves checkpoint `step`. wait=True returns once it is on disk. wait=False returns once
        the arrays are copied to host memory (the caller may then donate `state` to the next
        program and go on filling `metrics` in place) and writes them in a background thread,
        behind the next learning chunk; the next `save` or `wait` waits for it. A sweep over
        several processes always waits. The call is a critical section: a signal waits
        for it (`results.critical`); a process killed mid-write leaves an orbax temporary folder
        that `remove_incomplete` deletes, and the checkpoints before it intact."""
        # orbax copies device arrays to host and deep-copies host arrays before `save` returns (its
        # defaults: no device_host_max_bytes, deepcopy_host_arrays); several processes' commit is a
        # barrier between them, which stays in the driver's thread where a lost process is handled
        background = not wait and jax.process_count() == 1
        with results.critical():
            try:
                # quiet: orbax counts our own wait for the previous save (below) as this save's wait
                # and warns "consider checkpointing less frequently" about it
                with _quiet_orbax():
                    self._manager.save(step, args=ocp.args.Composite(
                        state=ocp.args.StandardSave(_encode(state)),
                        records=ocp.args.StandardSave(_encode(jax.tree.map(np.asarray, metrics))),
                        meta=ocp.args.JsonSave(meta),
                    ), force=True)
                faults.point("checkpoint-write")
                if not background:
                    self.wait()
            except BaseException:
                # leave no background write behind (it would fail again at interpreter exit); the
                # half-written step stays a temporary folder, and the previous checkpoint is intact
                with contextlib.suppress(Exception):
                    self.wait()
                raise

    def wait(self) -> None:
        """Returns once every checkpoint saved so far is on disk (raises what a background write raised)."""
        with _quiet_orbax():
            self._manager.wait_until_finished()

    def latest_step(self) -> int | None:
        with _quiet_orbax():
            return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        with _quiet_orbax():
            return list(self._manager.all_steps())

    def restore(self, step: int, abstract_state, abstract_metrics) -> tuple[Any, Any, dict]:
        """(state, metrics, meta) of checkpoint `step`; shapes and dtypes follow the abstract trees."""
        with _quiet_orbax():
            out = self._manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(_encode_abstract(abstract_state)),
                records=ocp.args.StandardRestore(_encode_abstract(abstract_metrics)),
                meta=ocp.args.JsonRestore(),
            ))
        return _decode(out.state, abstract_state), _decode(out.records, abstract_metrics), out.meta

    def delete(self, step: int) -> None:
        with _quiet_orbax():
            self._manager.delete(step)

    def close(self) -> None:
        self._manager.close()
