"""stac_brax.fast_prng: the unrolled threefry lowering on CPU gives the same bits as JAX's rolled one."""

import jax
import jax.numpy as jnp
import numpy as np

from stac_brax import fast_prng, networks


def _draws(key):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    mask = networks.MCDropout(0.01).apply({}, jnp.ones((256, 256)), deterministic=False, rngs={"dropout": k4})
    return (jax.random.bits(k1, (257, 3), jnp.uint32), jax.random.normal(k2, (64, 7)),
            jax.random.bernoulli(k3, 0.99, (256, 256)), jax.random.randint(k1, (300,), 0, 12_345), mask)


def _register_jax_default_cpu_lowering():
    # Earlier tests in the session may have unrolled it already (runner.compile_run does).
    from jax._src.interpreters import mlir
    from jax._src.random import threefry2x32 as threefry

    mlir.register_lowering(threefry.threefry2x32_p, threefry._threefry2x32_cpu_lowering_rule, platform="cpu")


def test_unrolled_threefry_gives_the_same_bits_and_a_straight_line_program():
    key = jax.random.key(11)
    _register_jax_default_cpu_lowering()
    rolled_text = jax.jit(lambda k: _draws(k)).lower(key).as_text()
    rolled = jax.device_get(jax.jit(lambda k: _draws(k))(key))
    assert fast_prng.unroll_threefry_on_cpu()
    unrolled_text = jax.jit(lambda k: _draws(k)).lower(key).as_text()  # a new function: traced and lowered again
    unrolled = jax.device_get(jax.jit(lambda k: _draws(k))(key))
    assert "stablehlo.while" in rolled_text and "stablehlo.while" not in unrolled_text
    for a, b in zip(rolled, unrolled):
        np.testing.assert_array_equal(a, b)
    assert fast_prng.unroll_threefry_on_cpu()  # idempotent

