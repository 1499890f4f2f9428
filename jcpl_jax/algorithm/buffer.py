"""Replay partitioned by training context: pure functions over a `ReplayBuffer` pytree.

Layout: one float32 array `rows` shaped `[K, capacity, width]`, partition k holding the transitions
of training context k, written as a ring; each transition is packed into one row, fields in the
order of `ReplayBuffer.layout` (s, a, s' first and adjacent: a context list's encoder input is one
slice of the rows). `position[k]` is the next slot to write and `count[k]` the filled slots, which
are always `[0, count[k])`.

- `add`: one scatter of packed rows.
- `sample`: uniform over all stored transitions (a partition with probability count/total, then
  a slot): one index draw, one gather.
- `sample_context`: h transitions of a given partition per batch element (Algorithm 1's context
  lists), uniform with replacement: one gather of shape [B, h].
One packed row instead of a field each: on a GPU each gather or scatter is a kernel launch of
its own, and an update is launch-bound (docs/performance.md). Fields are float32 or bool,
both exact in float32. No Python loops, no host round-trips, static shapes; vmap over seeds from
outside.
"""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    """(s, a, r, s', terminated, context); leading dims are the caller's."""

    obs: jax.Array  # (..., obs_size)
    action: jax.Array  # (..., action_size) in [-1, 1]
    reward: jax.Array  # (...,)
    next_obs: jax.Array  # (..., obs_size): s', the final observation if the episode ended
    terminated: jax.Array  # (...,) bool: no bootstrap from s'
    context: jax.Array  # (...,) or (..., d) the context the transition was collected in


# Packing order: s, a, s' adjacent (the encoder's input), then the rest.
_ORDER = ("obs", "action", "next_obs", "reward", "terminated", "context")
_EXACT = ("float32", "bool")  # dtypes a float32 row holds exactly


@struct.dataclass
class ReplayBuffer:
    rows: jax.Array  # (K, capacity, width) float32, one packed transition per slot
    position: jax.Array  # (K,) int32, next slot to write
    count: jax.Array  # (K,) int32, filled slots
    layout: tuple = struct.field(pytree_node=False)  # ((field, shape, dtype name), ...) in packing order

    @property
    def num_partitions(self) -> int:
        return self.count.shape[0]

    @property
    def capacity(self) -> int:
        return self.rows.shape[-2]

    @property
    def data(self) -> Transition:
        """Every slot unpacked: fields [K, capacity, ...] (empty slots are zeros)."""
        return unpack(self.layout, self.rows)


def pack(layout: tuple, t: Transition) -> jax.Array:
    """Transitions (fields (..., *shape)) -> rows (..., width) float32."""
    parts = []
    for name, shape, _ in layout:
        x = jnp.asarray(getattr(t, name))
        parts.append(x.reshape(x.shape[:x.ndim - len(shape)] + (-1,)).astype(jnp.float32))
    return jnp.concatenate(parts, -1)


def unpack(layout: tuple, rows: jax.Array) -> Transition:
    """Rows (..., width) -> transitions (fields (..., *shape)), each field back in its dtype."""
    fields, at = {}, 0
    for name, shape, dtype in layout:
        n = math.prod(shape)
        x = rows[..., at:at + n].reshape(rows.shape[:-1] + shape)
        fields[name] = x != 0 if dtype == "bool" else x.astype(dtype)
        at += n
    return Transition(**fields)


def init(example: Transition, num_partitions: int, capacity: int) -> ReplayBuffer:
    """An empty buffer of `num_partitions` x `capacity` slots shaped like one `example` transition."""
    layout = []
    for name in _ORDER:
        x = jnp.asarray(getattr(example, name))
        if x.dtype.name not in _EXACT:
            raise ValueError(f"replay fields must be float32 or bool, got {name} of dtype {x.dtype.name}")
        layout.append((name, tuple(x.shape), x.dtype.name))
    width = sum(math.prod(shape) for _, shape, _ in layout)
    zeros = jnp.zeros((num_partitions,), jnp.int32)
    return ReplayBuffer(rows=jnp.zeros((num_partitions, capacity, width), jnp.float32), position=zeros,
                        count=zeros, layout=tuple(layout))


def add(buffer: ReplayBuffer, batch: Transition, partition: jax.Array) -> ReplayBuffer:
    """Writes N transitions (`batch` fields [N, ...]) into partitions `partition` (N,) int32.

    Several transitions may go to one partition: they take consecutive slots, in batch order.
    """
    n = partition.shape[0]
    chex.assert_tree_shape_prefix(batch, (n,))
    for name, shape, dtype in buffer.layout:
        x = getattr(batch, name)
        if x.dtype.name != dtype or x.shape[1:] != shape:
            raise ValueError(f"replay.add: {name} is {x.dtype.name}{list(x.shape[1:])} per transition, "
                             f"the buffer holds {dtype}{list(shape)}")
    one_hot = jax.nn.one_hot(partition, buffer.num_partitions, dtype=jnp.int32)  # (N, K)
    rank = jnp.sum((jnp.cumsum(one_hot, 0) - one_hot) * one_hot, 1)  # earlier items of same partition
    slot = (buffer.position[partition] + rank) % buffer.capacity
    added = jnp.sum(one_hot, 0)
    return buffer.replace(
        rows=buffer.rows.at[partition, slot].set(pack(buffer.layout, batch)),
        position=(buffer.position + added) % buffer.capacity,
        count=jnp.minimum(buffer.count + added, buffer.capacity),
    )


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> tuple[Transition, jax.Array]:
    """`batch_size` transitions uniformly over all stored ones, and the partition of each (B,)."""
    ends = jnp.cumsum(buffer.count)  # (K,) exclusive end of each partition in a virtual concatenation
    flat = jax.random.randint(key, (batch_size,), 0, ends[-1])
    partition = jnp.searchsorted(ends, flat, side="right").astype(jnp.int32)
    slot = flat - (ends[partition] - buffer.count[partition])
    return unpack(buffer.layout, buffer.rows[partition, slot]), partition


def sample_context(
    buffer: ReplayBuffer, key: jax.Array, partition: jax.Array, list_size: int
) -> tuple[Transition, jax.Array]:
    """A context list per element of `partition` (B,): `list_size` transitions of that partition.

    Returns (transitions with fields [B, list_size, ...], valid (B,) bool). Slots are uniform
    with replacement among the partition's filled ones; `valid` is False where the partition is
    empty, and those lists hold garbage that the caller must mask (Algorithm 1: latent 0).
    """
    count = buffer.count[partition]  # (B,)
    u = jax.random.uniform(key, partition.shape + (list_size,))
    slot = jnp.minimum((u * count[:, None]).astype(jnp.int32), jnp.maximum(count[:, None] - 1, 0))
    return unpack(buffer.layout, buffer.rows[partition[:, None], slot]), count > 0
