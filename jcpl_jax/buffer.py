"""Replay partitioned by training context: pure functions over a `ReplayBuffer` pytree.

Layout: every field of `data` is shaped `[K, capacity, ...]`, partition k holding the transitions
of training context k, written as a ring. `position[k]` is the next slot to write and `count[k]`
the filled slots, which are always `[0, count[k])`.

- `sample`: uniform over all stored transitions (a partition with probability count/total, then
  a slot): one index draw, one gather.
- `sample_context`: h transitions of a given partition per batch element (Algorithm 1's context
  lists), uniform with replacement: one gather of shape [B, h].
No Python loops, no host round-trips, static shapes; vmap over seeds from outside.
"""

from __future__ import annotations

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
    context: jax.Array  # (...,) the context value the transition was collected in


@struct.dataclass
class ReplayBuffer:
    data: Transition  # fields [K, capacity, ...]
    position: jax.Array  # (K,) int32, next slot to write
    count: jax.Array  # (K,) int32, filled slots

    @property
    def num_partitions(self) -> int:
        return self.count.shape[0]

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[1]


def init(example: Transition, num_partitions: int, capacity: int) -> ReplayBuffer:
    """An empty buffer of `num_partitions` x `capacity` slots shaped like one `example` transition."""
    data = jax.tree.map(
        lambda x: jnp.zeros((num_partitions, capacity) + jnp.shape(x), jnp.asarray(x).dtype), example)
    zeros = jnp.zeros((num_partitions,), jnp.int32)
    return ReplayBuffer(data=data, position=zeros, count=zeros)


def add(buffer: ReplayBuffer, batch: Transition, partition: jax.Array) -> ReplayBuffer:
    """Writes N transitions (`batch` fields [N, ...]) into partitions `partition` (N,) int32.

    Several transitions may go to one partition: they take consecutive slots, in batch order.
    """
    n = partition.shape[0]
    chex.assert_tree_shape_prefix(batch, (n,))
    chex.assert_trees_all_equal_dtypes(batch, jax.tree.map(lambda x: x[0, 0], buffer.data))
    one_hot = jax.nn.one_hot(partition, buffer.num_partitions, dtype=jnp.int32)  # (N, K)
    rank = jnp.sum((jnp.cumsum(one_hot, 0) - one_hot) * one_hot, 1)  # earlier items of same partition
    slot = (buffer.position[partition] + rank) % buffer.capacity
    data = jax.tree.map(lambda d, x: d.at[partition, slot].set(x), buffer.data, batch)
    added = jnp.sum(one_hot, 0)
    return ReplayBuffer(
        data=data,
        position=(buffer.position + added) % buffer.capacity,
        count=jnp.minimum(buffer.count + added, buffer.capacity),
    )


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> tuple[Transition, jax.Array]:
    """`batch_size` transitions uniformly over all stored ones, and the partition of each (B,)."""
    ends = jnp.cumsum(buffer.count)  # (K,) exclusive end of each partition in a virtual concatenation
    flat = jax.random.randint(key, (batch_size,), 0, ends[-1])
    partition = jnp.searchsorted(ends, flat, side="right").astype(jnp.int32)
    slot = flat - (ends[partition] - buffer.count[partition])
    return jax.tree.map(lambda d: d[partition, slot], buffer.data), partition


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
    lists = jax.tree.map(lambda d: d[partition[:, None], slot], buffer.data)
    return lists, count > 0
