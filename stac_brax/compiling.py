"""A run's three programs, traced and compiled once: init, chunk and evaluate.

``compile_run(setup)`` compiles them for one run or a vmapped batch of runs (split
over devices where there are several); ``compile_announced`` says first what it
compiles and how long that took last time. Shapes are static, so a program is
compiled once per config and reused for every chunk.
"""

from __future__ import annotations

import concurrent.futures
import threading
import time
from typing import NamedTuple, Optional

import jax

from stac_brax import envs
from stac_brax import config as config_lib
from stac_brax import compile_cache, distributed, memory, python_loop, sweep
from stac_brax.eval_rollouts import make_evaluate
from stac_brax.loop import LoopState, init_loop_state, make_chunk
from stac_brax.run_setup import Setup

class Compiled(NamedTuple):
    """The run's three compiled programs; each is compiled once and reused.

    With several runs (``--seeds``/``--sweep``) each is vmapped over the run axis.
    """

    init: object  # (key, hparams) -> LoopState; keys (R,) and hparams with axis R for several runs
    chunk: object  # LoopState -> (LoopState, metrics); donates its argument
    evaluate: object  # (TrainState, key, hparams) -> metrics
    seconds: float  # compile time of all three
    devices: int = 1  # devices the run axis is split over (stac_brax.distributed)
    loop = "fused"

    def summary_fields(self, train_seconds: float) -> dict:
        """What this loop adds to a run's summary (python_loop.RunPrograms: its time split)."""
        if isinstance(self.evaluate, BackgroundCompile):  # not in compile_seconds
            return {"evaluation_compile_seconds": round(self.evaluate.seconds, 2)}
        return {}


def _run_axes(agent):
    """vmap axes of a batched LoopState: everything per run but the shared step counter.

    Keeping ``env_steps`` unbatched keeps the loop's ``lax.cond``s (warm-up,
    past total_steps) real branches instead of selects that would run both.
    """
    return LoopState(env_state=0, buffer=0, train=0, hparams=0, key=0, env_steps=None,
                     rule_state=None if agent.rule is None else 0)


class BackgroundCompile:
    """A program traced and compiled in a thread while training starts; calls wait for it.

    The first evaluation comes ``eval_every`` transitions after the start, so the
    evaluation program need not hold up the first chunk (with a warm compile
    cache its tracing and loading are a third of the start-up).
    """

    def __init__(self, compile_program):
        self._future = concurrent.futures.Future()

        def run():
            t0 = time.perf_counter()
            try:
                self._future.set_result((compile_program(), time.perf_counter() - t0))
            except BaseException as err:  # raised again by the first call
                self._future.set_exception(err)

        # Not a daemon: a process that ends while XLA compiles in a daemon thread aborts
        # (SIGABRT from the C++ runtime), so an early exit waits for this compile.
        threading.Thread(target=run, name="compile-evaluation").start()

    def __call__(self, *args):
        return self._future.result()[0](*args)

    @property
    def seconds(self) -> float:
        """Its compile time (waits for it)."""
        return self._future.result()[1]


def compile_run(setup: Setup, devices=None, specs: Optional[list] = None,
                background_evaluate: bool = False) -> Compiled:
    """Traces and compiles init, chunk and evaluate for ``setup`` (shapes are static).

    A batch of runs is split over ``devices`` (default: all of ``jax.devices()``)
    along its run axis, as many as divide the run count (stac_brax.distributed).
    ``specs``: the runs to batch (default: all of ``setup.cfg``'s; a worker's share).
    ``background_evaluate``: compile the evaluation in a thread (a
    :class:`BackgroundCompile`; not for programs split over devices), so that
    ``seconds`` counts init and chunk only.
    """
    cfg, env, agent, eval_env = setup
    t0 = time.perf_counter()
    specs = specs if specs is not None else sweep.runs(cfg)

    def init_one(k, hparams):
        return init_loop_state(cfg, env, agent, k, hparams)

    chunk_one, evaluate_one = make_chunk(cfg, env, agent), make_evaluate(cfg, eval_env, agent)
    if len(specs) == 1:
        key, hparams = jax.random.key(0), agent.hparams
        init_fn, chunk_fn, evaluate_fn = init_one, chunk_one, evaluate_one
    else:
        key, hparams = sweep.run_keys(specs), sweep.stacked_hparams(agent.hparams, specs)
        axes = _run_axes(agent)
        init_fn = jax.vmap(init_one, out_axes=axes)
        chunk_fn = jax.vmap(chunk_one, in_axes=(axes,), out_axes=(axes, 0))
        evaluate_fn = jax.vmap(evaluate_one)
    state_shape = jax.eval_shape(init_fn, key, hparams)
    if cfg.shard_envs:  # one run: config.validate refuses it with --seeds/--sweep
        mesh, used = distributed.env_mesh(cfg.num_envs, devices)
        if mesh is not None:
            # Every device holds the buffer and networks, and its share of the envs.
            memory.check_device_memory(memory.bytes_per_run(cfg, state_shape, 1), 1,
                                            mesh.devices.flat, replicated=True)
            init, chunk, evaluate = distributed.compile_env_sharded(
                init_fn, chunk_fn, evaluate_fn, key, hparams, state_shape, mesh, cfg.num_envs)
            return Compiled(init, chunk, evaluate, time.perf_counter() - t0, used)
    if len(specs) > 1:
        # A host (Gymnasium) env steps through a callback on the host: not split over devices.
        mesh, used = distributed.run_mesh(len(specs), jax.local_devices()[:1] if envs.is_host_env(cfg.env) else devices)
        memory.check_device_memory(memory.bytes_per_run(cfg, state_shape, len(specs)), len(specs),
                                        mesh.devices.flat if mesh is not None else jax.local_devices()[:1])
        if mesh is not None:
            init, chunk, evaluate = distributed.compile_sharded(init_fn, chunk_fn, evaluate_fn, key, hparams,
                                                                state_shape, mesh)
            return Compiled(init, chunk, evaluate, time.perf_counter() - t0, used)
    init = jax.jit(init_fn).lower(key, hparams).compile()
    chunk = jax.jit(chunk_fn, donate_argnums=0).lower(state_shape).compile()
    seconds = time.perf_counter() - t0
    # Started only now: tracing is Python, and a thread beside init's and chunk's would slow them.
    compile_evaluate = lambda: jax.jit(evaluate_fn).lower(state_shape.train, key, state_shape.hparams).compile()
    if background_evaluate:
        return Compiled(init, chunk, BackgroundCompile(compile_evaluate), seconds)
    evaluate = compile_evaluate()
    return Compiled(init, chunk, evaluate, time.perf_counter() - t0)


# Fields whose values change no compiled program: host-side settings and the traced
# hyperparameters (a nonzero dropout rate is traced too; only 0 versus nonzero matters).
PROGRAM_NEUTRAL_FIELDS = config_lib.fields_of_kind("host", "traced")


def compile_announced(setup: Setup, announce: bool = True, specs: Optional[list] = None) -> Compiled:
    """:func:`compile_run` (or, for ``--loop python``, ``python_loop.compile_programs``), saying
    first what it compiles and how long that took last time.

    The time is remembered beside the persistent compilation cache
    (:mod:`stac_brax.compile_cache`), keyed by the config's program-relevant fields.
    """
    cfg = setup.cfg
    key = compile_cache.program_key(config_lib.program_fields(cfg), PROGRAM_NEUTRAL_FIELDS)
    if announce:
        last = compile_cache.last_seconds(key)
        runs = len(specs if specs is not None else sweep.runs(cfg))
        what = f"{cfg.algo} on {cfg.env} ({cfg.num_envs} envs" + (f", {runs} runs" if runs > 1 else "") + ")"
        when = (f"last time {last:.0f} s" if last is not None else
                "first time: a minute or more on 2 CPU cores; later runs load it from the compile cache")
        print(f"compiling {what}: {when}", flush=True)
    if cfg.loop == "python":
        compiled = python_loop.compile_programs(setup)
    else:
        compiled = compile_run(setup, specs=specs, background_evaluate=True)
    compile_cache.record_seconds(key, compiled.seconds)
    if announce:
        later = " (the evaluation compiles in the background)" if isinstance(compiled.evaluate,
                                                                         BackgroundCompile) else ""
        print(f"compiled in {compiled.seconds:.1f} s{later}", flush=True)
    return compiled
