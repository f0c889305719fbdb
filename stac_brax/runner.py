"""Drives a run from Python: check inputs, compile once, call chunks, evaluate, write.

Python only runs between compiled chunks: it advances the progress bar,
evaluates every ``eval_every`` transitions, and writes the run directory.
Everything between two env steps happens inside the compiled chunk.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import NamedTuple, Optional

import jax
import numpy as np

import envs
from stac_brax import config as config_lib
from stac_brax import run_io
from stac_brax.config import Config, ConfigError
from stac_brax.evaluation import make_evaluate
from stac_brax.loop import init_loop_state, make_chunk
from stac_brax.replay_buffer import buffer_bytes
from stac_brax.stac import make_stac

# Leave headroom for XLA's own buffers, the networks and the envs.
MEMORY_FRACTION = 0.8


class Setup(NamedTuple):
    """A checked, resolved config with its env and agent (nothing compiled yet)."""

    cfg: Config
    env: object
    agent: object


def available_memory_bytes() -> int:
    import psutil

    return int(psutil.virtual_memory().available)


def check_memory(cfg: Config, obs_size: int, action_size: int) -> None:
    """Refuses a replay buffer that would not fit in this machine's free memory."""
    need = buffer_bytes(cfg.buffer_capacity, obs_size, action_size)
    have = available_memory_bytes()
    if need > MEMORY_FRACTION * have:
        raise ConfigError(
            f"replay buffer of {cfg.buffer_capacity} transitions needs {need / 2**30:.2f} GiB, "
            f"but only {have / 2**30:.2f} GiB is free; lower --buffer_size"
        )


def prepare(cfg: Config) -> Setup:
    """Validates ``cfg``, builds the env, fills presets, checks memory; compiles nothing."""
    try:
        cfg = dataclasses.replace(cfg, env=envs.canonical_name(cfg.env))
    except ValueError as err:
        raise ConfigError(str(err)) from None
    config_lib.validate(cfg.resolved(action_size=1))
    env = envs.make(cfg.env, episode_length=cfg.episode_length)
    cfg = cfg.resolved(action_size=env.action_size)
    config_lib.validate(cfg)
    check_memory(cfg, env.observation_size, env.action_size)
    agent = make_stac(cfg, env.observation_size, env.action_size)
    return Setup(cfg, env, agent)


class RunResult(NamedTuple):
    run_dir: Path
    rows: list
    summary: dict
    loop_state: object


class Compiled(NamedTuple):
    """The run's three compiled programs; each is compiled once and reused."""

    init: object  # key -> LoopState
    chunk: object  # LoopState -> (LoopState, metrics); donates its argument
    evaluate: object  # (TrainState, key, hparams) -> metrics
    seconds: float  # compile time of all three


def compile_run(setup: Setup) -> Compiled:
    """Traces and compiles init, chunk and evaluate for ``setup`` (shapes are static)."""
    cfg, env, agent = setup
    t0 = time.perf_counter()
    key = jax.random.key(0)
    init_fn = jax.jit(lambda k: init_loop_state(cfg, env, agent, k))
    init = init_fn.lower(key).compile()
    state_shape = jax.eval_shape(init_fn, key)
    chunk = jax.jit(make_chunk(cfg, env, agent), donate_argnums=0).lower(state_shape).compile()
    evaluate = jax.jit(make_evaluate(cfg, env, agent)).lower(
        state_shape.train, key, state_shape.hparams).compile()
    return Compiled(init, chunk, evaluate, time.perf_counter() - t0)


def train(cfg: Config, out: Optional[str] = None, progress: bool = True, setup: Optional[Setup] = None,
          compiled: Optional[Compiled] = None, write: bool = True) -> RunResult:
    """Trains ``cfg`` and writes its run directory; returns rows, summary and final state.

    ``setup`` and ``compiled`` let callers (tests, notebooks) reuse a prepared
    env and agent and their compiled programs across runs; ``cfg.seed`` is then
    the only thing that changes. ``write=False`` writes no run directory.
    """
    run_dir = Path(out or cfg.out or run_io.default_run_dir(cfg))
    if write:
        run_io.check_writable(run_dir)  # before anything slow, so a typo costs nothing
    setup = setup or prepare(cfg)
    cfg = dataclasses.replace(setup.cfg, seed=cfg.seed)
    compiled = compiled or compile_run(setup)
    chunk, evaluate = compiled.chunk, compiled.evaluate

    key = jax.random.key(cfg.seed)
    k_init, k_eval = jax.random.split(key)
    loop_state = compiled.init(k_init)

    if write:
        run_dir.mkdir(parents=True)
        run_io.write_json(run_dir / "config.json", cfg.to_dict())

    bar = _progress_bar(cfg, progress)
    rows: list[dict] = []
    train_seconds = eval_seconds = 0.0
    env_steps, next_eval = 0, cfg.eval_every
    eval_index = 0
    while env_steps < cfg.total_steps:
        t = time.perf_counter()
        loop_state, chunk_metrics = chunk(loop_state)
        chunk_metrics = {k: float(v) for k, v in jax.device_get(chunk_metrics).items()}
        new_steps = int(loop_state.env_steps)
        train_seconds += time.perf_counter() - t
        bar.update(new_steps - env_steps)
        env_steps = new_steps

        if env_steps >= next_eval or env_steps >= cfg.total_steps:
            t = time.perf_counter()
            eval_key = jax.random.fold_in(k_eval, eval_index)
            eval_metrics = {k: float(v) for k, v in
                            jax.device_get(evaluate(loop_state.train, eval_key, loop_state.hparams)).items()}
            eval_seconds += time.perf_counter() - t
            eval_index += 1
            next_eval = (env_steps // cfg.eval_every + 1) * cfg.eval_every
            row = {"env_steps": env_steps, **eval_metrics, **chunk_metrics,
                   "train_seconds": round(train_seconds, 3), "eval_seconds": round(eval_seconds, 3)}
            _check_finite(row, env_steps)
            rows.append(row)
            bar.set_postfix(eval_return=f"{eval_metrics['eval_return']:.1f}")
            if write:
                run_io.write_metrics_csv(run_dir / "metrics.csv", rows)
    bar.close()

    total_seconds = train_seconds + eval_seconds
    summary = {
        "env_steps": env_steps,
        "final_eval_return": rows[-1]["eval_return"],
        "final_eval_return_std": rows[-1]["eval_return_std"],
        "mean_eval_return": float(np.mean([r["eval_return"] for r in rows])),
        "compile_seconds": round(compiled.seconds, 2),
        "train_seconds": round(train_seconds, 2),
        "eval_seconds": round(eval_seconds, 2),
        "eval_fraction": round(eval_seconds / max(total_seconds, 1e-9), 4),
        "env_steps_per_second": round(env_steps / max(train_seconds, 1e-9), 1),
        "updates": int(loop_state.train.num_updates),
    }
    if write:
        run_io.save_checkpoint(run_dir / "checkpoint.msgpack", loop_state.train)
        run_io.write_json(run_dir / "summary.json", summary)
        run_io.plot_learning_curve(rows, run_dir / "learning_curve.png", f"{cfg.algo.upper()} on {cfg.env}")
    if progress:
        print(
            f"done: {env_steps} transitions, final eval return {summary['final_eval_return']:.1f}; "
            f"compile {summary['compile_seconds']:.0f}s, train {summary['train_seconds']:.0f}s "
            f"({summary['env_steps_per_second']:.0f} env-steps/s), eval {summary['eval_seconds']:.0f}s "
            f"({100 * summary['eval_fraction']:.1f}% of run time)"
            + (f"; run directory {run_dir}" if write else "")
        )
    return RunResult(run_dir, rows, summary, loop_state)


def _check_finite(row: dict, env_steps: int) -> None:
    for name, value in row.items():
        if not math.isfinite(value):
            raise FloatingPointError(f"{name} became {value} at {env_steps} transitions; run stopped")


def _progress_bar(cfg: Config, enabled: bool):
    from tqdm.auto import tqdm

    return tqdm(total=cfg.total_steps, unit="step", unit_scale=True, disable=not enabled,
                desc=f"{cfg.algo} {cfg.env}", dynamic_ncols=True)
