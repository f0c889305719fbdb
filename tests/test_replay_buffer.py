"""Ring buffer: exact contents across wrap-around, sampling range, memory figure."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stac_brax import replay_buffer
from stac_brax.replay_buffer import Transition


def _batch(start, n, obs=3, act=2):
    ids = jnp.arange(start, start + n, dtype=jnp.float32)
    return Transition(
        obs=jnp.repeat(ids[:, None], obs, 1),
        action=jnp.repeat(ids[:, None], act, 1),
        reward=ids,
        next_obs=jnp.repeat(ids[:, None] + 0.5, obs, 1),
        terminated=(ids % 2),
    )


def test_wraparound_overwrites_oldest_rows_exactly():
    buf = replay_buffer.init(5, 3, 2)
    insert = jax.jit(replay_buffer.insert)
    buf = insert(buf, _batch(0, 3))  # rows 0,1,2
    assert int(buf.size) == 3 and int(buf.ptr) == 3
    buf = insert(buf, _batch(3, 3))  # rows 3,4 then wraps to 0
    assert int(buf.size) == 5 and int(buf.ptr) == 1
    np.testing.assert_array_equal(np.asarray(buf.data.reward), [5, 1, 2, 3, 4])
    buf = insert(buf, _batch(6, 3))  # rows 1,2,3
    np.testing.assert_array_equal(np.asarray(buf.data.reward), [5, 6, 7, 8, 4])
    np.testing.assert_array_equal(np.asarray(buf.data.next_obs[:, 0]), [5.5, 6.5, 7.5, 8.5, 4.5])
    np.testing.assert_array_equal(np.asarray(buf.data.terminated), [1, 0, 1, 0, 0])
    assert int(buf.size) == 5 and int(buf.ptr) == 4


def test_sampling_only_draws_filled_rows_and_covers_them():
    buf = replay_buffer.init(100, 3, 2)
    buf = replay_buffer.insert(buf, _batch(10, 7))  # rows 0..6 hold ids 10..16
    batch = jax.jit(replay_buffer.sample, static_argnums=2)(buf, jax.random.key(0), 4096)
    ids = np.asarray(batch.reward)
    assert set(np.unique(ids)) == set(range(10, 17))
    # Fields of a sampled row stay aligned.
    np.testing.assert_array_equal(np.asarray(batch.obs[:, 0]), ids)
    np.testing.assert_array_equal(np.asarray(batch.next_obs[:, 0]), ids + 0.5)


def test_insert_larger_than_capacity_is_refused():
    with pytest.raises(ValueError, match="capacity"):
        replay_buffer.insert(replay_buffer.init(2, 3, 2), _batch(0, 3))


def test_buffer_bytes_matches_allocation():
    buf = replay_buffer.init(1000, 7, 3)
    allocated = sum(x.nbytes for x in jax.tree_util.tree_leaves(buf.data))
    assert replay_buffer.buffer_bytes(1000, 7, 3) == allocated
