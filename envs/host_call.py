"""An ordered host callback that hands the host function numpy arrays directly.

``jax.experimental.io_callback(..., ordered=True)`` first ``device_put``\\ s the
host copies of its arguments into jax Arrays (``io_callback_impl``) before it
calls the host function, which then converts them back with ``np.asarray``.
For the Gymnasium bridge's small per-step arrays that round trip is most of a
host call: ~60 us per call against ~6 us without it (``benchmarks/
gym_bridge_speed.py``'s ``noop`` column, docs/envs.md), and it is paid once
per vector step, so at one env it decides whether the bridge keeps up with a
plain Python loop.

:func:`ordered_host_call` is a primitive with io_callback's ordered IO effect
(so JAX threads the same effect token through ``scan``/``cond``/``while``,
and calls run in program order exactly as io_callback's) whose lowering calls
the host function with the numpy arrays XLA hands to the callback. It uses
JAX's internal ``emit_python_callback`` (``jax._src.callback``, JAX 0.4.3x to
0.10 at least); where that is missing, :data:`FAST` is False and every call
goes through the public ``io_callback`` instead, with the same results.
Not vmappable (neither is an ordered io_callback).
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import numpy as np
from jax.experimental import io_callback

try:  # private JAX internals: any failure falls back to the public io_callback
    from jax._src import callback as _callback
    from jax._src import core as _core
    from jax._src import dispatch as _dispatch
    from jax._src.interpreters import batching as _batching
    from jax._src.interpreters import mlir as _mlir

    _emit = _callback.emit_python_callback
    _EFFECT = _callback._OrderedIOEffect

    host_call_p = _core.Primitive("ordered_host_call")
    host_call_p.multiple_results = True
    host_call_p.def_impl(functools.partial(_dispatch.apply_primitive, host_call_p))

    @host_call_p.def_effectful_abstract_eval
    def _abstract_eval(*avals, fn, result_avals):
        del avals, fn
        return result_avals, {_EFFECT}

    def _lowering(ctx, *args, fn, result_avals):
        del result_avals
        token = ctx.tokens_in.get(_EFFECT)
        results, token, _ = _emit(ctx, fn, token, list(args), ctx.avals_in, ctx.avals_out,
                                  has_side_effect=True, returns_token=True)
        ctx.set_tokens_out(ctx.tokens_in.update_tokens(_mlir.TokenSet({_EFFECT: token})))
        return results

    def _refuse_vmap(args, dims, **params):
        raise ValueError("cannot vmap an ordered host call (like an ordered io_callback); "
                         "use the bridge's callback='pure' to vmap")

    _batching.primitive_batchers[host_call_p] = _refuse_vmap
    # Not cacheable: the lowered module holds a handle to this process's Python function.
    _mlir.register_lowering(host_call_p, _lowering, cacheable=False)
    FAST = True
except (ImportError, AttributeError):  # pragma: no cover - another JAX's internals
    host_call_p = None
    FAST = False


class _Flat:
    """``fn(*arrays) -> array`` as the tuple-returning, hashable callable the lowering calls."""

    def __init__(self, fn: Callable[..., np.ndarray]):
        self.fn = fn

    def __call__(self, *arrays):
        return (self.fn(*arrays),)

    def __eq__(self, other):
        return isinstance(other, _Flat) and other.fn == self.fn

    def __hash__(self):
        return hash(self.fn)


def ordered_host_call(fn: Callable[..., np.ndarray], result: jax.ShapeDtypeStruct, *args: jax.Array,
                      fast: bool = True) -> jax.Array:
    """``fn(*args)`` on the host, in program order; like ``io_callback(fn, result, *args, ordered=True)``.

    Args:
      fn: host function of numpy arrays returning one numpy array of ``result``'s shape and dtype.
      result: shape and dtype of the one result.
      args: JAX arrays (any shapes).
      fast: False forces the public io_callback (for comparisons).

    An exception raised by ``fn`` surfaces as JAX's runtime error carrying its message.
    """
    if not (fast and FAST):
        return io_callback(fn, result, *args, ordered=True)
    aval = _core.ShapedArray(result.shape, result.dtype)
    return host_call_p.bind(*args, fn=_Flat(fn), result_avals=(aval,))[0]


__all__ = ["FAST", "ordered_host_call"]
