"""A fixed-capacity ring buffer of transitions held in JAX arrays.

Inserts write a batch of rows in place at ``(ptr + i) % capacity`` (a scatter,
never a roll or a copy of the storage), so the buffer can live inside the
compiled training loop. Sampling is uniform over the filled part.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

BYTES_PER_FLOAT = 4


@flax.struct.dataclass
class Transition:
    """One transition or a batch of them; leading axes are batch axes."""

    obs: jax.Array  # (..., obs_dim)
    action: jax.Array  # (..., act_dim)
    reward: jax.Array  # (...,)
    next_obs: jax.Array  # (..., obs_dim), the true s' even where the episode ended
    terminated: jax.Array  # (...,), 1.0 where s' is terminal (no bootstrap)


@flax.struct.dataclass
class ReplayBuffer:
    """Storage (capacity, ...) per Transition field, write pointer and fill count."""

    data: Transition
    ptr: jax.Array  # int32 (), next row to write
    size: jax.Array  # int32 (), rows filled so far (<= capacity)

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[0]


def buffer_bytes(capacity: int, obs_size: int, action_size: int) -> int:
    """Bytes the storage of ``init`` needs: obs and next_obs, action, reward, terminated."""
    return capacity * (2 * obs_size + action_size + 2) * BYTES_PER_FLOAT


def init(capacity: int, obs_size: int, action_size: int) -> ReplayBuffer:
    """An empty buffer of ``capacity`` float32 rows."""
    zeros = lambda *shape: jnp.zeros((capacity, *shape), jnp.float32)
    data = Transition(
        obs=zeros(obs_size),
        action=zeros(action_size),
        reward=zeros(),
        next_obs=zeros(obs_size),
        terminated=zeros(),
    )
    return ReplayBuffer(data=data, ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def insert(buffer: ReplayBuffer, batch: Transition) -> ReplayBuffer:
    """Writes a batch (n, ...) of transitions, overwriting the oldest rows once full.

    n must not exceed the capacity (each row index is written once).
    """
    n = batch.reward.shape[0]
    capacity = buffer.capacity
    if n > capacity:
        raise ValueError(f"cannot insert {n} transitions into a buffer of capacity {capacity}")
    idx = (buffer.ptr + jnp.arange(n, dtype=jnp.int32)) % capacity
    data = jax.tree_util.tree_map(lambda store, rows: store.at[idx].set(rows), buffer.data, batch)
    return ReplayBuffer(
        data=data,
        ptr=(buffer.ptr + n) % capacity,
        size=jnp.minimum(buffer.size + n, capacity),
    )


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> Transition:
    """Draws batch_size rows uniformly (with replacement) from the filled part.

    The buffer must hold at least one row.
    """
    idx = jax.random.randint(key, (batch_size,), 0, buffer.size)
    return jax.tree_util.tree_map(lambda store: store[idx], buffer.data)
