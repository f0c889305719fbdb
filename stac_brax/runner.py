"""Drives a run from Python: check inputs, compile once, call chunks, evaluate, write.

Python only runs between compiled chunks: it advances the progress bar,
evaluates every ``eval_every`` transitions, and writes the run directory.
Everything between two env steps happens inside the compiled chunk.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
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
from stac_brax.algos import make_agent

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


def check_memory(cfg: Config, env) -> None:
    """Refuses a replay buffer, env batch or eval batch that would not fit in free memory."""
    per_env = sum(x.size * x.dtype.itemsize for x in
                  jax.tree_util.tree_leaves(jax.eval_shape(env.reset, jax.random.key(0))))
    # Eval keeps per-step reward, log-prob, mu and alive (float32) for every episode.
    needs = {
        f"replay buffer of {cfg.buffer_capacity} transitions": buffer_bytes(
            cfg.buffer_capacity, env.observation_size, env.action_size),
        f"batch of {cfg.num_envs} training envs": cfg.num_envs * per_env,
        f"evaluation batch of {cfg.eval_episodes} episodes": cfg.eval_episodes * (
            2 * per_env + cfg.episode_length * 4 * 4),
    }
    have = available_memory_bytes()
    if sum(needs.values()) > MEMORY_FRACTION * have:
        what, need = max(needs.items(), key=lambda item: item[1])
        flag = {"replay": "--buffer_size", "batch": "--num_envs", "evaluation": "--eval_episodes"}[what.split()[0]]
        raise ConfigError(f"{what} needs {need / 2**30:.2f} GiB, but only {have / 2**30:.2f} GiB is free; "
                          f"lower {flag}")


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
    check_memory(cfg, env)
    agent = make_agent(cfg, env.observation_size, env.action_size)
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


class DivergenceError(FloatingPointError):
    """A loss, parameter or return became non-finite; the message names it and the step."""


# Checkpoints up to this size are written at every evaluation; larger ones less
# often, so that writing them stays a small share of the run time.
CHECKPOINT_BYTES_PER_EVAL = 256 * 2**20


# Settings that change no compiled program: a reused Setup/Compiled accepts new values.
HOST_SIDE_FIELDS = ("seed", "checkpoint_every", "out")


def default_checkpoint_every(cfg: Config, state_bytes: int) -> int:
    """Transitions between resume checkpoints: every eval, fewer for big states."""
    return cfg.eval_every * max(1, math.ceil(state_bytes / CHECKPOINT_BYTES_PER_EVAL))


def train(cfg: Config, out: Optional[str] = None, progress: bool = True, setup: Optional[Setup] = None,
          compiled: Optional[Compiled] = None, write: bool = True, resume: Optional[str] = None,
          overwrite: bool = False) -> RunResult:
    """Trains ``cfg`` and writes its run directory; returns rows, summary and final state.

    ``setup`` and ``compiled`` let callers (tests, notebooks) reuse a prepared
    env and agent and their compiled programs across runs; only the fields in
    HOST_SIDE_FIELDS (seed, checkpointing, output) are then taken from ``cfg``. ``write=False`` writes no run directory.
    ``resume`` continues the run in that directory from its last checkpoint
    (``cfg`` must be the run's stored config); the result equals an
    uninterrupted run's. ``overwrite`` replaces an existing ``out`` directory.
    """
    if resume is not None:
        run_dir = Path(resume)
        run_io.check_resumable(run_dir)
        saved = run_io.read_run_state(run_dir / run_io.RESUME_FILE)  # a corrupt file fails before compiling
    else:
        run_dir = Path(out or cfg.out or run_io.default_run_dir(cfg))
        if write:
            run_io.check_writable(run_dir, overwrite=overwrite)  # before anything slow
    setup = setup or prepare(cfg)
    cfg = dataclasses.replace(setup.cfg, **{name: getattr(cfg, name) for name in HOST_SIDE_FIELDS})
    compiled = compiled or compile_run(setup)
    chunk, evaluate = compiled.chunk, compiled.evaluate

    key = jax.random.key(cfg.seed)
    k_init, k_eval = jax.random.split(key)
    loop_state = compiled.init(k_init)
    state_bytes = sum(x.nbytes for x in jax.tree_util.tree_leaves(loop_state))
    checkpoint_every = cfg.checkpoint_every or default_checkpoint_every(cfg, state_bytes)
    counters = {"env_steps": 0, "next_eval": cfg.eval_every, "eval_index": 0, "next_checkpoint": checkpoint_every,
                "train_seconds": 0.0, "eval_seconds": 0.0}
    rows: list[dict] = []
    if resume is not None:
        loop_state, counters = run_io.restore_run_state(saved, loop_state)
        del saved
        # Rows written after the checkpoint are recomputed identically below.
        rows = [r for r in run_io.read_metrics_csv(run_dir / "metrics.csv")
                if r["env_steps"] <= counters["env_steps"]] if (run_dir / "metrics.csv").exists() else []
    elif write:
        if overwrite and run_dir.exists():
            shutil.rmtree(run_dir)
        run_dir.mkdir(parents=True)
        run_io.write_json(run_dir / "config.json", cfg.to_dict())

    bar = _progress_bar(cfg, progress, initial=counters["env_steps"])
    env_steps = counters["env_steps"]
    while env_steps < cfg.total_steps:
        t = time.perf_counter()
        loop_state, chunk_metrics = chunk(loop_state)
        chunk_metrics = {k: float(v) for k, v in jax.device_get(chunk_metrics).items()}
        new_steps = int(loop_state.env_steps)
        counters["train_seconds"] += time.perf_counter() - t
        _check_finite(chunk_metrics, new_steps)
        bar.update(new_steps - env_steps)
        env_steps = counters["env_steps"] = new_steps

        if env_steps >= counters["next_eval"] or env_steps >= cfg.total_steps:
            t = time.perf_counter()
            eval_key = jax.random.fold_in(k_eval, counters["eval_index"])
            eval_metrics = {k: float(v) for k, v in
                            jax.device_get(evaluate(loop_state.train, eval_key, loop_state.hparams)).items()}
            counters["eval_seconds"] += time.perf_counter() - t
            _check_finite(eval_metrics, env_steps)
            counters["eval_index"] += 1
            counters["next_eval"] = (env_steps // cfg.eval_every + 1) * cfg.eval_every
            chunk_metrics.pop("nonfinite_params")
            rows.append({"env_steps": env_steps, **eval_metrics, **chunk_metrics,
                         "train_seconds": round(counters["train_seconds"], 3),
                         "eval_seconds": round(counters["eval_seconds"], 3)})
            bar.set_postfix(eval_return=f"{eval_metrics['eval_return']:.1f}")
            if write:
                run_io.write_metrics_csv(run_dir / "metrics.csv", rows)
        if write and (env_steps >= counters["next_checkpoint"] or env_steps >= cfg.total_steps):
            counters["next_checkpoint"] = (env_steps // checkpoint_every + 1) * checkpoint_every
            run_io.save_run_state(run_dir / run_io.RESUME_FILE, loop_state, counters)
    bar.close()

    train_seconds, eval_seconds = counters["train_seconds"], counters["eval_seconds"]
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
        "checkpoint_every": checkpoint_every,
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


def _check_finite(metrics: dict, env_steps: int) -> None:
    """Raises DivergenceError naming the first non-finite metric (or parameters)."""
    if metrics.get("nonfinite_params", 0.0) != 0.0:
        raise DivergenceError(f"network parameters became non-finite before {env_steps} transitions; "
                              "run stopped, last good checkpoint kept")
    for name, value in metrics.items():
        if not math.isfinite(value):
            raise DivergenceError(f"{name} became {value} before {env_steps} transitions; "
                                  "run stopped, last good checkpoint kept")


def _progress_bar(cfg: Config, enabled: bool, initial: int = 0):
    from tqdm.auto import tqdm

    return tqdm(total=cfg.total_steps, initial=initial, unit="step", unit_scale=True, disable=not enabled,
                desc=f"{cfg.algo} {cfg.env}", dynamic_ncols=True)
