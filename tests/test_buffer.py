"""Partitioned replay: filled slots only, per-context lists, uniformity, ring wraparound."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from jcpl_jax.algorithm import buffer as replay
from jcpl_jax.algorithm.buffer import Transition


def _example():
    return Transition(obs=jnp.zeros(2), action=jnp.zeros(1), reward=jnp.float32(0),
                      next_obs=jnp.zeros(2), terminated=jnp.bool_(False), context=jnp.float32(0))


def _items(ids, partition):
    """Transitions whose every field encodes a unique id >= 1 (and context = partition + 1)."""
    ids = jnp.asarray(ids, jnp.float32)
    return Transition(obs=jnp.stack([ids, ids], -1), action=ids[:, None], reward=ids,
                      next_obs=jnp.stack([ids, -ids], -1), terminated=ids > 1e9,
                      context=jnp.asarray(partition, jnp.float32) + 1)


def _fill(counts, capacity):
    """Buffer with counts[k] transitions in partition k; ids k*1000 + j + 1."""
    buf = replay.init(_example(), len(counts), capacity)
    add = jax.jit(replay.add)
    for k, c in enumerate(counts):
        if c:
            buf = add(buf, _items(k * 1000 + np.arange(c) + 1, [k] * c), jnp.full((c,), k, jnp.int32))
    return buf


def test_sample_only_filled_slots_and_uniform_over_partitions():
    counts = [10, 100, 0, 40]
    buf = _fill(counts, capacity=128)
    batch, partition = jax.jit(replay.sample, static_argnums=2)(buf, jax.random.PRNGKey(0), 30000)
    ids = np.asarray(batch.reward).astype(np.int64)
    assert ids.min() >= 1  # no empty (zero) slot was ever drawn
    np.testing.assert_array_equal(ids // 1000, np.asarray(partition))  # partition matches content
    assert np.all(ids % 1000 <= np.asarray(counts)[np.asarray(partition)])
    # chi-square over partitions of unequal fill: P(k) = count_k / total
    observed = np.bincount(np.asarray(partition), minlength=4)
    expected = np.asarray(counts) / sum(counts) * len(ids)
    keep = expected > 0
    assert observed[~keep].sum() == 0
    assert stats.chisquare(observed[keep], expected[keep]).pvalue > 1e-3
    # and uniform over the slots of one partition
    slots = ids[np.asarray(partition) == 1] % 1000
    assert stats.chisquare(np.bincount(slots, minlength=101)[1:]).pvalue > 1e-3


def test_biased_sampler_would_fail_the_uniformity_check():
    """The chi-square check above has power: a partition-uniform sampler is rejected."""
    counts = np.array([10, 100, 40])
    rng = np.random.default_rng(0)
    partition = rng.integers(0, 3, 30000)  # uniform over partitions, ignoring their fill
    expected = counts / counts.sum() * 30000
    assert stats.chisquare(np.bincount(partition, minlength=3), expected).pvalue < 1e-6


def test_sample_context_returns_only_that_context():
    buf = _fill([5, 50, 7], capacity=64)
    partition = jnp.array([0, 1, 2, 1, 0], jnp.int32)
    lists, valid = jax.jit(replay.sample_context, static_argnums=3)(buf, jax.random.PRNGKey(1), partition, 20)
    assert lists.reward.shape == (5, 20) and lists.obs.shape == (5, 20, 2)
    assert bool(valid.all())
    np.testing.assert_array_equal(np.asarray(lists.context), np.broadcast_to(np.asarray(partition)[:, None] + 1, (5, 20)))
    np.testing.assert_array_equal(np.asarray(lists.reward) // 1000, np.broadcast_to(partition[:, None], (5, 20)))
    assert np.asarray(lists.reward).min() >= 1


def test_sample_context_of_empty_partition_is_invalid():
    buf = _fill([5, 0], capacity=8)
    _, valid = replay.sample_context(buf, jax.random.PRNGKey(0), jnp.array([0, 1], jnp.int32), 4)
    assert valid.tolist() == [True, False]


def test_several_items_per_partition_in_one_add():
    buf = replay.init(_example(), 2, 8)
    buf = replay.add(buf, _items([1, 2, 3, 4], [0, 1, 0, 0]), jnp.array([0, 1, 0, 0], jnp.int32))
    assert buf.count.tolist() == [3, 1] and buf.position.tolist() == [3, 1]
    assert np.asarray(buf.data.reward[0, :3]).tolist() == [1, 3, 4]
    assert float(buf.data.reward[1, 0]) == 2


def test_add_checks_dtypes_at_trace_time():
    buf = replay.init(_example(), 1, 4)
    bad = _items([1], [0]).replace(terminated=jnp.zeros((1,), jnp.float32))
    with pytest.raises(ValueError, match="terminated is float32"):
        replay.add(buf, bad, jnp.zeros((1,), jnp.int32))


@settings(max_examples=25, deadline=None)
@given(st.lists(st.lists(st.integers(0, 2), min_size=1, max_size=4), min_size=1, max_size=12),
       st.integers(1, 5))
def test_wraparound_keeps_the_newest(adds, capacity):
    """Property: after any sequence of adds, partition k holds its last `capacity` items."""
    buf = replay.init(_example(), 3, capacity)
    history = {0: [], 1: [], 2: []}
    next_id = 1
    for parts in adds:
        ids = list(range(next_id, next_id + len(parts)))
        next_id += len(parts)
        buf = replay.add(buf, _items(ids, parts), jnp.asarray(parts, jnp.int32))
        for i, p in zip(ids, parts):
            history[p].append(i)
    for k in range(3):
        newest = history[k][-capacity:]
        assert int(buf.count[k]) == len(newest)
        stored = np.asarray(buf.data.reward[k, : int(buf.count[k])]).astype(int).tolist()
        assert sorted(stored) == sorted(newest)


def test_vmappable_over_seeds():
    buf = _fill([5, 9], capacity=16)
    bufs = jax.tree.map(lambda x: jnp.stack([x, x, x]), buf)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    batch, part = jax.vmap(lambda b, k: replay.sample(b, k, 7))(bufs, keys)
    assert batch.obs.shape == (3, 7, 2) and part.shape == (3, 7)
    assert not np.array_equal(np.asarray(batch.reward[0]), np.asarray(batch.reward[1]))


def test_rows_pack_s_a_s_next_adjacent_and_unpack_exactly():
    """One packed row per transition: s, a, s' are its first columns (the encoder's input is one
    slice), and every field comes back with its dtype and value."""
    buf = _fill([3], capacity=4)
    assert buf.rows.shape == (1, 4, 2 + 1 + 2 + 3) and buf.rows.dtype == jnp.float32
    ids = np.arange(3) + 1.0
    np.testing.assert_array_equal(np.asarray(buf.rows[0, :3, :5]),
                                  np.stack([ids, ids, ids, ids, -ids], -1))  # obs, action, next_obs
    t = replay.unpack(buf.layout, buf.rows[0, :3])
    assert t.terminated.dtype == jnp.bool_ and t.obs.shape == (3, 2) and t.reward.shape == (3,)
    np.testing.assert_array_equal(np.asarray(t.next_obs), np.stack([ids, -ids], -1))
    assert not bool(t.terminated.any())


def test_init_rejects_a_field_a_float32_row_cannot_hold():
    with pytest.raises(ValueError, match="context of dtype int32"):
        replay.init(_example().replace(context=jnp.int32(0)), 1, 4)
