"""stac_brax.threefry draws exactly jax.random's bits, without the rolled CPU loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stac_brax import networks, threefry


@pytest.mark.parametrize("shape", [(), (1,), (7, 5), (256, 256), (3, 4, 64)])
def test_bits_and_masks_equal_jax_random(shape):
    for seed in (0, 1, 2**31 + 7):
        key = jax.random.PRNGKey(seed)
        np.testing.assert_array_equal(threefry.random_bits(key, shape), jax.random.bits(key, shape, jnp.uint32))
        for p in (0.5, 0.99, 0.995):
            np.testing.assert_array_equal(threefry.bernoulli(key, p, shape), jax.random.bernoulli(key, p, shape))


def test_typed_keys_traced_rates_and_vmap_match_jax_random():
    typed = jax.random.key(11)
    np.testing.assert_array_equal(threefry.bernoulli(typed, 0.9, (64, 8)), jax.random.bernoulli(typed, 0.9, (64, 8)))
    # The training loop's keys are typed: they take the unrolled hash, not the fallback.
    jaxpr = str(jax.make_jaxpr(lambda k: threefry.bernoulli(k, 0.9, (64, 8)))(typed))
    assert "threefry2x32" not in jaxpr and "random_bits" not in jaxpr

    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    rates = jnp.array([0.5, 0.9, 0.99, 1.0], jnp.float32)
    ours = jax.jit(jax.vmap(lambda k, p: threefry.bernoulli(k, p, (32, 16))))(keys, rates)
    theirs = jax.vmap(lambda k, p: jax.random.bernoulli(k, p, (32, 16)))(keys, rates)
    np.testing.assert_array_equal(ours, theirs)
    assert bool(ours[3].all())  # keep probability 1 keeps everything


def test_other_prng_impls_defer_to_jax_random():
    key = jax.random.key(5, impl="rbg")
    np.testing.assert_array_equal(threefry.bernoulli(key, 0.7, (40, 3)), jax.random.bernoulli(key, 0.7, (40, 3)))
    assert "random_bits" in str(jax.make_jaxpr(lambda k: threefry.bernoulli(k, 0.7, (40, 3)))(key))


def test_dropout_mask_is_one_fused_hash_not_a_while_loop():
    layer = networks.MCDropout(0.01)
    x = jnp.ones((256, 256))
    key = jax.random.PRNGKey(0)
    jaxpr = jax.make_jaxpr(lambda k: layer.apply({}, x, deterministic=False, rngs={"dropout": k}))(key)
    text = str(jaxpr)
    assert "while" not in text and "threefry2x32" not in text
    # The mask is jax.random.bernoulli's, drawn from the rng flax hands the layer.
    out = layer.apply({}, x, deterministic=False, rngs={"dropout": key})
    kept = np.asarray(out != 0)
    assert 0.98 < kept.mean() < 1.0
    np.testing.assert_allclose(np.asarray(out)[kept], 1.0 / 0.99, rtol=1e-6)
