"""Orbax checkpoints of a whole sweep: state, the metrics so far, and where it stands.

One checkpoint step = the number of learning iterations done. A checkpoint holds:
- `state`: the stacked `RunState` of every run (params, optimiser states, replay, env states, keys);
- `records`: the per-iteration metrics recorded so far (host arrays), so curves survive a resume
  (orbax reserves the item name `metrics` for its own use);
- `meta`: JSON (iterations done, labels, seeds, and the trees' layout fingerprint).
Orbax writes each step to a temporary folder and renames it when complete, so a crash mid-save
leaves the previous checkpoint intact.

Each tree is saved packed: its leaves, each flattened to [leading axis, -1], concatenated along
the second axis per (dtype, leading size), so a sweep's ~120 state leaves are 3-4 arrays of
[runs, n] with the runs axis's sharding. Orbax's cost is per array (~10 ms each for a tiny state on
the 2-core CPU: a 150-leaf save took 1.3-1.7 s against 0.15 s for one array), and
packing also drops the zero-size leaves orbax refuses (MJX's `Data.act` of a model without
activations is (N, 0)). `meta["layout"]` fingerprints the leaves' paths, shapes and dtypes: a
checkpoint of another layout (an older version's) is refused by name, never unpacked wrongly.

`meta["digest"]` holds two 32-bit checksums of every packed array (`digest`), computed where the
array lives (on the device for the state) at save and again after a restore: orbax reads array
bytes flipped on disk back without complaint, so a checkpoint whose arrays changed is refused by
name instead of restored with wrong values.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from jcpl_jax import faults, files


LAYOUT_KEY = "layout"
DIGEST_KEY = "digest"


def _lead(shape) -> int:
    """A leaf's rows in its packed array (a scalar is one row)."""
    return shape[0] if shape else 1


def _width(shape) -> int:
    """A leaf's columns in its packed array."""
    return int(np.prod(shape[1:])) if shape else 1


def _group(shape, dtype) -> str:
    """The packed array a leaf goes to: one per (dtype, leading size)."""
    return f"{np.dtype(dtype).name}x{_lead(shape)}"


def _groups(leaves) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for i, x in enumerate(leaves):
        out.setdefault(_group(x.shape, x.dtype), []).append(i)
    return out


def layout(*trees) -> str:
    """Fingerprint of the trees' leaf paths, shapes and dtypes (what unpacking relies on)."""
    parts = [f"{jax.tree_util.keystr(k)}:{tuple(x.shape)}:{np.dtype(x.dtype).name}"
             for tree in trees for k, x in jax.tree_util.tree_flatten_with_path(tree)[0]]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]


def _pack_leaves(leaves, xp) -> dict[str, Any]:
    """{group: [lead, n]} concatenations of `leaves` (xp: numpy or jax.numpy); empty groups left out."""
    packed = {}
    for key, idx in _groups(leaves).items():
        parts = [xp.reshape(leaves[i], (_lead(leaves[i].shape), -1)) for i in idx]
        if sum(p.shape[1] for p in parts):
            packed[key] = xp.concatenate(parts, axis=1)
    return packed


def _unpack_leaves(packed, abstract_leaves, xp) -> list:
    """Inverse of `_pack_leaves` given the leaves' shapes (an absent group: its leaves are all empty)."""
    out = [None] * len(abstract_leaves)
    for key, idx in _groups(abstract_leaves).items():
        at = 0
        for i in idx:
            s = abstract_leaves[i]
            n = _width(s.shape)
            if key in packed:
                out[i] = xp.reshape(packed[key][:, at:at + n], s.shape)
            else:
                out[i] = xp.zeros(s.shape, s.dtype)
            at += n
    return out


def _sharding(leaf):
    return getattr(leaf, "sharding", None)


_WEIGHT = 0x9E3779B1  # odd, so every word's weight 2 i K + 1 is odd: one changed word always shows


def digest(x, xp) -> tuple:
    """(sum of words, sum of words x odd position weights), both mod 2^32, of an array's bytes read
    as uint32 words (1- and 2-byte items widened, 8-byte items split); xp: numpy or jax.numpy,
    which agree bit for bit. Integer sums do not depend on the order of the reduction, so a sharded
    array's digest is its host copy's."""
    unsigned = {1: xp.uint8, 2: xp.uint16, 4: xp.uint32, 8: xp.uint32}[np.dtype(x.dtype).itemsize]
    if xp is np:
        words = np.ascontiguousarray(x).view(unsigned).astype(np.uint32).ravel()
    else:
        words = (x.astype(jnp.uint8) if x.dtype == jnp.bool_ else jax.lax.bitcast_convert_type(x, unsigned))
        words = words.astype(jnp.uint32).ravel()
    i = xp.arange(words.size, dtype=xp.uint32)
    weights = i * xp.uint32(2 * _WEIGHT % 2**32) + xp.uint32(1)
    return xp.sum(words, dtype=xp.uint32), xp.sum(words * weights, dtype=xp.uint32)


def _digests(packed, xp) -> dict[str, tuple]:
    return {key: digest(value, xp) for key, value in packed.items()}


@jax.jit
def _pack_device(leaves):
    packed = _pack_leaves(leaves, jnp)
    return packed, _digests(packed, jnp)


_digests_device = jax.jit(lambda packed: _digests(packed, jnp))


def _on_device(packed) -> bool:
    return bool(packed) and all(isinstance(v, jax.Array) for v in packed.values())


def _host_ints(digests) -> dict[str, list[int]]:
    """Digests as JSON ints, in one transfer (a device scalar is replicated: any process reads its
    own copy)."""
    local = {key: [x.addressable_data(0) if isinstance(x, jax.Array) else x for x in pair]
             for key, pair in digests.items()}
    return {key: [int(v) for v in pair] for key, pair in jax.device_get(local).items()}


def _pack(tree) -> tuple[dict[str, Any], dict[str, list[int]]]:
    """The packed arrays of `tree` and their digests: on the device (one small program, the runs
    axis's sharding propagated) for device arrays, on the host for host arrays."""
    leaves = jax.tree.leaves(tree)
    if leaves and all(isinstance(x, jax.Array) for x in leaves):
        packed, digests = _pack_device(leaves)
    else:
        packed = _pack_leaves([np.asarray(x) for x in leaves], np)
        digests = _digests(packed, np)
    return packed, _host_ints(digests)


def _verify(item: str, packed, saved: dict | None) -> None:
    """Raises ValueError naming the packed arrays of `item` whose digests differ from the
    one saved with it (a checkpoint without digests is not checked)."""
    if saved is None:
        return
    got = _host_ints(_digests_device(packed) if _on_device(packed) else
                     _digests({k: np.asarray(v) for k, v in packed.items()}, np))
    bad = sorted(k for k in set(got) | set(saved) if got.get(k) != saved.get(k))
    if bad:
        raise ValueError(f"its {item} arrays {', '.join(bad)} fail their checksum (bytes changed on disk)")


def _abstract_packed(abstract_leaves) -> dict[str, jax.ShapeDtypeStruct]:
    out = {}
    for key, idx in _groups(abstract_leaves).items():
        first = abstract_leaves[idx[0]]
        n = sum(_width(abstract_leaves[i].shape) for i in idx)
        if n:
            out[key] = jax.ShapeDtypeStruct((_lead(first.shape), n), first.dtype, sharding=_sharding(first))
    return out


def _unpack(packed, abstract):
    """`abstract`'s tree from its packed arrays: device arrays (each leaf with its abstract sharding,
    where the abstract tree has them) from device arrays, host arrays from host arrays."""
    leaves, treedef = jax.tree.flatten(abstract)
    if _on_device(packed):
        shardings = [_sharding(s) for s in leaves]
        unpack = jax.jit(lambda p: _unpack_leaves(p, leaves, jnp), out_shardings=shardings if all(shardings) else None)
        return jax.tree.unflatten(treedef, unpack(packed))
    return jax.tree.unflatten(treedef, _unpack_leaves({k: np.asarray(v) for k, v in packed.items()}, leaves, np))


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
        for it (`files.critical`); a process killed mid-write leaves an orbax temporary folder
        that `remove_incomplete` deletes, and the checkpoints before it intact."""
        # orbax copies device arrays to host and deep-copies host arrays before `save` returns (its
        # defaults: no device_host_max_bytes, deepcopy_host_arrays); several processes' commit is a
        # barrier between them, which stays in the driver's thread where a lost process is handled
        background = not wait and jax.process_count() == 1
        with files.critical():
            try:
                (packed_state, state_digest), (packed_records, records_digest) = _pack(state), _pack(metrics)
                # quiet: orbax counts our own wait for the previous save (below) as this save's wait
                # and warns "consider checkpointing less frequently" about it
                with _quiet_orbax():
                    self._manager.save(step, args=ocp.args.Composite(
                        state=ocp.args.StandardSave(packed_state),
                        records=ocp.args.StandardSave(packed_records),
                        meta=ocp.args.JsonSave({**meta, LAYOUT_KEY: layout(state, metrics),
                                                DIGEST_KEY: {"state": state_digest, "records": records_digest}}),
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
        """(state, metrics, meta) of checkpoint `step`; shapes, dtypes and shardings follow the
        abstract trees. Raises ValueError("Structure mismatch ...") for a checkpoint of another layout,
        ValueError("... fail their checksum ...") for one whose arrays changed on disk."""
        with _quiet_orbax():
            meta = self._manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
            saved, expected = meta.pop(LAYOUT_KEY, None), layout(abstract_state, abstract_metrics)
            digests = meta.pop(DIGEST_KEY, {})
            if saved != expected:
                raise ValueError(f"Structure mismatch: checkpoint {step}'s trees have layout {saved}, "
                                 f"this version's {expected}")
            out = self._manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(_abstract_packed(jax.tree.leaves(abstract_state))),
                records=ocp.args.StandardRestore(_abstract_packed(jax.tree.leaves(abstract_metrics))),
            ))
        _verify("state", out.state, digests.get("state"))
        _verify("records", out.records, digests.get("records"))
        return _unpack(out.state, abstract_state), _unpack(out.records, abstract_metrics), meta

    def delete(self, step: int) -> None:
        with _quiet_orbax():
            self._manager.delete(step)

    def close(self) -> None:
        self._manager.close()
