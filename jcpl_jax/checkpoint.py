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

    def save(self, step: int, state, metrics, meta: dict[str, Any]) -> None:
        """Saves (and waits: a checkpoint that returns is on disk). A critical section: a signal
        waits for it (`results.critical`); a process killed mid-write leaves an orbax temporary
        folder that `remove_incomplete` deletes."""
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
                self._manager.wait_until_finished()
            except BaseException:
                # leave no background write behind (it would fail again at interpreter exit); the
                # half-written step stays a temporary folder, and the previous checkpoint is intact
                with _quiet_orbax(), contextlib.suppress(Exception):
                    self._manager.wait_until_finished()
                raise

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
