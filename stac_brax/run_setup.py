"""Before anything compiles: a run's config checked and resolved, its env and agent built,
and the memory and disk its state will need.

``prepare(cfg)`` gives a :class:`Setup`, which :mod:`stac_brax.compiling` turns into
programs and :mod:`stac_brax.runner` trains.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax

from stac_brax import envs
from stac_brax import config as config_lib
from stac_brax import distributed, loggers, memory, sweep
from stac_brax.config import Config, ConfigError
from stac_brax.loop import init_loop_state, stores_episodes
from stac_brax.replay_buffer import buffer_bytes
from stac_brax.algos import make_agent

# Leave headroom for XLA's own buffers, the networks and the envs.
MEMORY_FRACTION = 0.8


class Setup(NamedTuple):
    """A checked, resolved config with its env and agent (nothing compiled yet)."""

    cfg: Config
    env: object  # training envs
    agent: object
    eval_env: object  # evaluation envs: the same MJX env, separate instances for a host-side env


def check_memory(cfg: Config, env, runs: int = 1, episode_fields: bool = False) -> None:
    """Refuses a replay buffer, env batch or eval batch that would not fit in free memory.

    ``runs``: runs trained together (seeds x sweep settings), each with its own
    buffer, envs and eval batch. ``episode_fields``: the buffer also keeps the agent's
    rule's episode fields (``loop.stores_episodes``).
    """
    per_env = sum(x.size * x.dtype.itemsize for x in
                  jax.tree_util.tree_leaves(jax.eval_shape(env.reset, jax.random.key(0))))
    # Eval keeps per-step reward, log-prob, mu and alive (float32) for every episode.
    needs = {
        f"replay buffer of {cfg.buffer_capacity} transitions": buffer_bytes(
            cfg.buffer_capacity, env.observation_size, env.action_size, episode_fields=episode_fields),
        f"batch of {cfg.num_envs} training envs": cfg.num_envs * per_env,
        f"evaluation batch of {cfg.eval_episodes} episodes": cfg.eval_episodes * (
            2 * per_env + cfg.episode_length * 4 * 4),
    }
    have = memory.available_memory_bytes()
    if runs > 1 and runs * sum(needs.values()) > MEMORY_FRACTION * have:
        raise ConfigError(f"{runs} runs (seeds x sweep settings) need {runs * sum(needs.values()) / 2**30:.2f} GiB "
                          f"for their replay buffers, envs and eval batches, but only {have / 2**30:.2f} GiB is free; "
                          "lower --buffer_size, --seeds or the sweep")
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
    early = cfg.resolved(action_size=1)
    config_lib.validate(early)
    loggers.check_available(early)
    # The time limit is needed to build the env; the rest of the presets need its action size.
    cfg = dataclasses.replace(cfg, episode_length=early.episode_length)
    # A batch of runs vmaps the env step: the Gymnasium bridge then needs its vmappable callback.
    options = {"callback": "pure"} if envs.is_host_env(cfg.env) and sweep.num_runs(cfg) > 1 else {}
    if cfg.shard_envs and envs.is_host_env(cfg.env):
        raise ConfigError(f"--shard_envs: {cfg.env} steps on the host through Gymnasium, not on devices; "
                          "drop --shard_envs")
    # With several processes, the env's arrays go to this process's device (distributed.local_devices_first).
    with distributed.local_devices_first():
        try:
            env = envs.make(cfg.env, episode_length=cfg.episode_length, **options)
        except ValueError as err:  # e.g. a Gymnasium env with a discrete action space
            raise ConfigError(str(err)) from None
        cfg = cfg.resolved(action_size=env.action_size)
        config_lib.validate(cfg)
        agent = make_agent(cfg, env.observation_size, env.action_size)  # builds modules only: nothing is traced
        check_memory(cfg, env, runs=len(sweep.runs(cfg)), episode_fields=stores_episodes(agent))
        eval_env = env.for_evaluation() if hasattr(env, "for_evaluation") else env
    return Setup(cfg, env, agent, eval_env)


def checkpoint_bytes(setup: Setup) -> int:
    """Bytes a run's files need on disk at a checkpoint: the resume file (the whole loop state)
    and the final checkpoint (the train state), for every run of the batch; traced, not compiled."""
    state = jax.eval_shape(lambda key: init_loop_state(setup.cfg, setup.env, setup.agent, key), jax.random.key(0))
    return len(sweep.runs(setup.cfg)) * (memory.tree_bytes(state) + memory.tree_bytes(state.train))
