"""A fixed-capacity ring buffer of transitions held in JAX arrays.

Inserts write a batch of rows in place at ``(ptr + i) % capacity`` (a scatter,
never a roll or a copy of the storage), so the buffer can live inside the
compiled training loop. Sampling is uniform over the filled part.

Two per-row fields are optional, for rules that read whole episodes back out
of the buffer (:mod:`stac_brax.adaptive_beta`): the behaviour policy's
``log_prob`` log pi(a|s) at collection time and the ``truncated`` flag (the
time limit ended the episode; ``terminated`` is always there). They exist only
in a buffer made by ``init(..., episode_fields=True)``; without them a
``Transition`` holds ``None`` there, which is no pytree leaf, so the buffer's
leaves, their key paths and its memory are exactly those of a buffer that never
had the fields (resume checkpoints store leaves by key path).
"""

from __future__ import annotations

from typing import Optional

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
    # Optional (None: absent, no leaf): see the module docstring.
    log_prob: Optional[jax.Array] = None  # (...,), log pi(a|s) of the acting policy when a was drawn
    truncated: Optional[jax.Array] = None  # (...,), 1.0 where the time limit ended the episode at s'

    @property
    def has_episode_fields(self) -> bool:
        """Whether ``log_prob`` and ``truncated`` are present."""
        return self.log_prob is not None and self.truncated is not None


@flax.struct.dataclass
class ReplayBuffer:
    """Storage (capacity, ...) per Transition field, write pointer and fill count."""

    data: Transition
    ptr: jax.Array  # int32 (), next row to write
    size: jax.Array  # int32 (), rows filled so far (<= capacity)

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[0]


def buffer_bytes(capacity: int, obs_size: int, action_size: int, episode_fields: bool = False) -> int:
    """Bytes the storage of ``init`` needs: obs and next_obs, action, reward, terminated,
    and with ``episode_fields`` log_prob and truncated."""
    per_row = 2 * obs_size + action_size + 2 + (2 if episode_fields else 0)
    return capacity * per_row * BYTES_PER_FLOAT


def init(capacity: int, obs_size: int, action_size: int, episode_fields: bool = False) -> ReplayBuffer:
    """An empty buffer of ``capacity`` float32 rows.

    ``episode_fields``: also store ``log_prob`` and ``truncated`` per row. Off, the
    buffer is exactly the one this module always made (same leaves, same memory).
    """
    zeros = lambda *shape: jnp.zeros((capacity, *shape), jnp.float32)
    extra = dict(log_prob=zeros(), truncated=zeros()) if episode_fields else {}
    data = Transition(
        obs=zeros(obs_size),
        action=zeros(action_size),
        reward=zeros(),
        next_obs=zeros(obs_size),
        terminated=zeros(),
        **extra,
    )
    return ReplayBuffer(data=data, ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def _check_fields(store: Transition, batch: Transition) -> None:
    """Refuses a batch whose optional fields differ from the buffer's (a trace-time check)."""
    for name in ("log_prob", "truncated"):
        if (getattr(store, name) is None) != (getattr(batch, name) is None):
            has = "has" if getattr(store, name) is not None else "lacks"
            raise ValueError(f"the buffer {has} the optional field {name!r} but the inserted batch does not "
                             "match; make the buffer with init(..., episode_fields=...) to suit the rows")


def insert(buffer: ReplayBuffer, batch: Transition) -> ReplayBuffer:
    """Writes a batch (n, ...) of transitions, overwriting the oldest rows once full.

    n must not exceed the capacity (each row index is written once). The batch
    has the optional fields exactly where the buffer has them.
    """
    n = batch.reward.shape[0]
    capacity = buffer.capacity
    if n > capacity:
        raise ValueError(f"cannot insert {n} transitions into a buffer of capacity {capacity}")
    _check_fields(buffer.data, batch)
    idx = (buffer.ptr + jnp.arange(n, dtype=jnp.int32)) % capacity
    data = jax.tree_util.tree_map(lambda store, rows: store.at[idx].set(rows), buffer.data, batch)
    return ReplayBuffer(
        data=data,
        ptr=(buffer.ptr + n) % capacity,
        size=jnp.minimum(buffer.size + n, capacity),
    )


def truncate_last_rows(buffer: ReplayBuffer, count: int) -> ReplayBuffer:
    """Marks the ``count`` rows written last as truncated where they are not terminal.

    For a run whose envs start new episodes mid-way (a resumed run on host envs):
    the episodes in progress end there, and a reader of whole episodes
    (:mod:`stac_brax.adaptive_beta`) bootstraps them at their last s' instead of
    joining them to the next episode in the same env's rows. A buffer without
    episode fields is returned as it is (its TD targets read ``terminated`` only).
    """
    data = buffer.data
    if data.truncated is None:
        return buffer
    rows = (buffer.ptr - 1 - jnp.arange(count)) % buffer.capacity
    cut = jnp.where(jnp.arange(count) < buffer.size, 1.0 - data.terminated[rows], data.truncated[rows])
    truncated = data.truncated.at[rows].set(jnp.maximum(data.truncated[rows], cut))
    return buffer.replace(data=data.replace(truncated=truncated))


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> Transition:
    """Draws batch_size rows uniformly (with replacement) from the filled part.

    The buffer must hold at least one row. The batch has the buffer's optional
    fields (None where it has none).
    """
    idx = jax.random.randint(key, (batch_size,), 0, buffer.size)
    return jax.tree_util.tree_map(lambda store: store[idx], buffer.data)
