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


# -- the optional episode fields (log_prob, truncated) -------------------------------------------

OLD_LEAF_NAMES = [".data.obs", ".data.action", ".data.reward", ".data.next_obs", ".data.terminated", ".ptr",
                  ".size"]


def _names(tree):
    return [jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


def _episode_batch(start, n):
    ids = jnp.arange(start, start + n, dtype=jnp.float32)
    return _batch(start, n).replace(log_prob=-ids, truncated=(ids % 3 == 0).astype(jnp.float32))


def test_without_episode_fields_the_buffer_is_unchanged():
    buf = replay_buffer.init(10, 3, 2)
    assert _names(buf) == OLD_LEAF_NAMES
    assert buf.data.log_prob is None and buf.data.truncated is None and not buf.data.has_episode_fields
    assert replay_buffer.buffer_bytes(10, 3, 2) == 10 * (2 * 3 + 2 + 2) * 4
    buf = replay_buffer.insert(buf, _batch(0, 4))
    assert _names(buf) == OLD_LEAF_NAMES
    batch = replay_buffer.sample(buf, jax.random.key(0), 8)
    assert batch.log_prob is None and batch.truncated is None


def test_episode_fields_are_stored_wrapped_and_sampled_aligned():
    buf = replay_buffer.init(5, 3, 2, episode_fields=True)
    assert _names(buf) == OLD_LEAF_NAMES[:5] + [".data.log_prob", ".data.truncated", ".ptr", ".size"]
    insert = jax.jit(replay_buffer.insert)
    buf = insert(buf, _episode_batch(0, 3))
    buf = insert(buf, _episode_batch(3, 3))  # wraps to row 0
    np.testing.assert_array_equal(np.asarray(buf.data.reward), [5, 1, 2, 3, 4])
    np.testing.assert_array_equal(np.asarray(buf.data.log_prob), [-5, -1, -2, -3, -4])
    np.testing.assert_array_equal(np.asarray(buf.data.truncated), [0, 0, 0, 1, 0])
    batch = replay_buffer.sample(buf, jax.random.key(1), 64)
    np.testing.assert_array_equal(np.asarray(batch.log_prob), -np.asarray(batch.reward))
    np.testing.assert_array_equal(np.asarray(batch.truncated), (np.asarray(batch.reward) % 3 == 0))


def test_buffer_bytes_with_episode_fields_matches_allocation():
    buf = replay_buffer.init(1000, 7, 3, episode_fields=True)
    allocated = sum(x.nbytes for x in jax.tree_util.tree_leaves(buf.data))
    assert replay_buffer.buffer_bytes(1000, 7, 3, episode_fields=True) == allocated
    assert allocated == replay_buffer.buffer_bytes(1000, 7, 3) + 2 * 1000 * 4


def test_insert_refuses_rows_that_do_not_match_the_buffers_fields():
    with pytest.raises(ValueError, match="log_prob"):
        replay_buffer.insert(replay_buffer.init(10, 3, 2, episode_fields=True), _batch(0, 2))
    with pytest.raises(ValueError, match="log_prob"):
        replay_buffer.insert(replay_buffer.init(10, 3, 2), _episode_batch(0, 2))


def test_resume_file_of_the_old_buffer_structure_loads(tmp_path):
    """A buffer saved by the code before the optional fields (its own 5-field Transition)
    restores into today's buffer without them."""
    import flax.struct

    from stac_brax import run_io, run_state

    @flax.struct.dataclass
    class OldTransition:
        obs: jax.Array
        action: jax.Array
        reward: jax.Array
        next_obs: jax.Array
        terminated: jax.Array

    @flax.struct.dataclass
    class OldBuffer:
        data: OldTransition
        ptr: jax.Array
        size: jax.Array

    new = replay_buffer.insert(replay_buffer.init(6, 3, 2), _batch(0, 4))
    old = OldBuffer(data=OldTransition(**{f: getattr(new.data, f) for f in OldTransition.__dataclass_fields__}),
                    ptr=new.ptr, size=new.size)
    run_state.save_run_state(tmp_path / run_io.RESUME_FILE, old, {"env_steps": 4})
    restored, progress = run_state.load_run_state(tmp_path / run_io.RESUME_FILE, replay_buffer.init(6, 3, 2))
    assert progress == {"env_steps": 4} and restored.data.log_prob is None
    for a, b in zip(jax.tree_util.tree_leaves(restored), jax.tree_util.tree_leaves(new)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_truncate_last_rows_marks_the_cut_episodes_and_wraps_around():
    buf = replay_buffer.init(6, 3, 2, episode_fields=True)
    for step in range(4):  # 2 envs x 4 vector steps into 6 rows: the last step wraps to rows 0-1
        batch = _batch(step, 2)
        terminated = jnp.asarray([0.0, 1.0]) if step == 3 else jnp.zeros(2)
        buf = replay_buffer.insert(buf, batch.replace(terminated=terminated, log_prob=jnp.zeros(2),
                                                      truncated=jnp.zeros(2)))
    cut = replay_buffer.truncate_last_rows(buf, 2)
    expected = np.zeros(6)
    expected[0] = 1.0  # env 0's episode, cut; env 1's (row 1) ended by termination: no flag
    np.testing.assert_array_equal(np.asarray(cut.data.truncated), expected)
    np.testing.assert_array_equal(np.asarray(cut.data.terminated), np.asarray(buf.data.terminated))
    # Fewer rows than envs written: only those rows.
    part = replay_buffer.insert(replay_buffer.init(6, 3, 2, episode_fields=True),
                                _batch(0, 1).replace(log_prob=jnp.zeros(1), truncated=jnp.zeros(1)))
    np.testing.assert_array_equal(np.asarray(replay_buffer.truncate_last_rows(part, 2).data.truncated),
                                  [1, 0, 0, 0, 0, 0])
    plain = replay_buffer.insert(replay_buffer.init(6, 3, 2), _batch(0, 2))
    assert replay_buffer.truncate_last_rows(plain, 2) is plain
