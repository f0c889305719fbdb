"""Dropout masks from an unrolled Threefry-2x32 hash: the same bits as ``jax.random``, 8x cheaper on CPU.

JAX lowers the ``threefry2x32`` primitive on CPU with its 20 rounds rolled into
a 5-trip XLA ``while`` loop (every other platform gets them unrolled). Each trip
writes its arrays back to memory, so a 256 x 256 Bernoulli mask costs ~5 ns per
element on this project's 2-core machine, and an update at dropout > 0 draws
ten of them: ~3.3 ms of a 4-10 ms update. Written as plain ``jnp`` integer ops,
the hash fuses into one XLA elementwise loop: ~0.65 ns per element
(docs/performance.md, "Dropout masks").

:func:`bernoulli` reproduces ``jax.random.bernoulli`` bit for bit: the same
counter layout (``iota_2x32_shape``: a 64-bit element index split into two
uint32 words), the same hash, the same bits-to-float conversion. Keys and
seeds therefore draw the same masks as before; the floats around them may
round differently, since XLA fuses the mask into other kernels. Where
that equivalence is not guaranteed (another default PRNG, or
``jax_threefry_partitionable`` off), it defers to ``jax.random.bernoulli``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)


def _rotate_left(x, d: int):
    return (x << np.uint32(d)) | (x >> np.uint32(32 - d))


def threefry2x32(k1, k2, x1, x2):
    """The Threefry-2x32 block cipher with 20 rounds, unrolled.

    Args:
      k1, k2: uint32 scalars, the key words.
      x1, x2: uint32 arrays of one shape, the counter words.
    Returns:
      Two uint32 arrays of that shape.
    """
    ks = (k1, k2, k1 ^ k2 ^ _PARITY)
    x = [x1 + ks[0], x2 + ks[1]]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x[0] = x[0] + x[1]
            x[1] = x[0] ^ _rotate_left(x[1], r)
        x[0] = x[0] + ks[(i + 1) % 3]
        x[1] = x[1] + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x[0], x[1]


def _is_typed(key) -> bool:
    return jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)


def _same_bits_as_jax_random(key) -> bool:
    """True where jax.random draws bits the way :func:`random_bits` does."""
    if _is_typed(key):
        impl_name = str(jax.random.key_impl(key))
    else:
        impl_name = str(jax.config.jax_default_prng_impl)
    return "threefry2x32" in impl_name and bool(jax.config.jax_threefry_partitionable)


def _key_words(key):
    data = jax.random.key_data(key) if _is_typed(key) else key
    return data[0], data[1]


def random_bits(key, shape) -> jax.Array:
    """uint32 bits of ``shape``, equal to ``jax.random.bits(key, shape)`` (threefry, partitionable).

    Args:
      key: a threefry key, raw uint32 (2,) or typed.
      shape: static output shape, fewer than 2**32 elements.
    """
    size = math.prod(shape)
    if size >= 2**32:
        raise ValueError(f"random_bits: {size} elements; at most 2**32 - 1 are supported")
    k1, k2 = _key_words(key)
    # iota_2x32_shape: the element index as (high word, low word); the high word is 0 here.
    low = lax.iota(np.uint32, size).reshape(shape)
    bits1, bits2 = threefry2x32(k1, k2, jnp.zeros(shape, np.uint32), low)
    return bits1 ^ bits2


def bernoulli(key, p, shape) -> jax.Array:
    """Boolean mask of ``shape``, True with probability ``p``; equals ``jax.random.bernoulli(key, p, shape)``.

    ``p`` may be a traced float32 scalar (a swept dropout rate).
    """
    if not _same_bits_as_jax_random(key):
        return jax.random.bernoulli(key, p, shape)
    bits = random_bits(key, shape)
    # jax.random.uniform's conversion: 23 random mantissa bits under exponent 0 give [1, 2).
    floats = lax.bitcast_convert_type((bits >> np.uint32(9)) | np.uint32(0x3F800000), jnp.float32) - 1.0
    return lax.max(jnp.float32(0.0), floats) < p
