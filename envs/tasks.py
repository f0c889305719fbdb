"""The paper's eight tasks: one registry, read by :mod:`stac_brax.envs` (what a name builds),
:mod:`stac_brax.config` (Table 5's presets per task) and the benchmarks.

Plain Python, so that reading it imports neither JAX nor MuJoCo.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

BRAX_PREFIX = "brax:"  # Brax's own version of an env: brax:hopper
GYM_PREFIX = "gym:"  # a Gymnasium env through the bridge: gym:Hopper-v4
FAST_SUFFIX = "_fast"  # this project's faster, not v4-equivalent variant: hopper_fast


class Task(NamedTuple):
    """One of the paper's tasks."""

    name: str  # this project's name for it (--env)
    gym_id: str  # its Gymnasium id: the name the paper's tables give
    episode_length: int  # Gymnasium's registered time limit
    # Stepped on the host through the Gymnasium bridge (envs/gym_bridge.py): no JAX implementation.
    # The others are Gymnasium's MuJoCo-v4 written on MJX (envs/gym_v4.py).
    bridged: bool = False


TASKS = {task.name: task for task in (
    Task("ant", "Ant-v4", 1000),
    Task("halfcheetah", "HalfCheetah-v4", 1000),
    Task("hopper", "Hopper-v4", 1000),
    Task("humanoid", "Humanoid-v4", 1000),
    Task("inverted_double_pendulum", "InvertedDoublePendulum-v4", 1000),
    Task("walker2d", "Walker2d-v4", 1000),
    Task("BipedalWalker-v3", "BipedalWalker-v3", 1600, bridged=True),
    Task("BipedalWalkerHardcore-v3", "BipedalWalkerHardcore-v3", 2000, bridged=True),
)}
_BY_GYM_ID = {task.gym_id.lower(): task for task in TASKS.values()}


def task_of(env_name: str) -> Optional[Task]:
    """The paper task that an env name runs or varies: its name or Gymnasium id (any case), its
    faster variant (``hopper_fast``), Brax's version (``brax:hopper``) or the Gymnasium original
    through the bridge (``gym:Hopper-v4``); None for any other env."""
    name = env_name.removeprefix(BRAX_PREFIX).removeprefix(GYM_PREFIX).removesuffix(FAST_SUFFIX)
    return TASKS.get(name) or _BY_GYM_ID.get(name.lower())
