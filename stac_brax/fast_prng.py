"""Threefry on CPU as straight-line code instead of XLA ``while`` loops: same bits, faster.

JAX lowers the threefry2x32 hash on CPU with its rounds rolled into a 5-trip
``while`` loop (to keep compile times down), and on every other platform
unrolled. On XLA:CPU each trip of that loop is a few separate thunks, so every
random draw of the update (the batch indices, the policy's Gaussian noise, and
above all the Monte-Carlo dropout masks: ten 256 x 256 masks per STAC update
at dropout > 0) pays loop overhead instead of running as one fused kernel.
:func:`unroll_threefry_on_cpu` registers JAX's own unrolled lowering for CPU
too. It is the same algorithm, so every random bit is unchanged
(``tests/test_fast_prng.py``); measured effect (docs/performance.md):
97-103 -> 121-145 STAC updates/s at humanoid sizes with dropout 0.01, no
change at dropout 0.

It changes how the process lowers ``threefry2x32`` from then on, like an XLA
flag: :func:`stac_brax.runner.compile_run` calls it before tracing, so every
program this project compiles uses it. It uses JAX internals
(``jax._src.random.threefry2x32``); where they are missing it does nothing
and returns False.
"""

from __future__ import annotations

def unroll_threefry_on_cpu() -> bool:
    """Registers the unrolled threefry2x32 lowering for CPU (idempotent); returns whether it is in effect."""
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32 as threefry
    except ImportError:  # pragma: no cover - another JAX's layout
        return False
    rule = getattr(threefry, "_threefry2x32_lowering_rule", None)
    primitive = getattr(threefry, "threefry2x32_p", None)
    if rule is None or primitive is None:  # pragma: no cover
        return False
    mlir.register_lowering(primitive, rule, platform="cpu")
    return True


__all__ = ["unroll_threefry_on_cpu"]
