"""The environment layer: ``envs.make(name)`` returns a Brax-API env.

Every env returned here has ``reset(rng) -> State`` and
``step(state, action) -> State`` for ONE env (batch with ``jax.vmap``), actions
in [-1, 1]^action_size, and is wrapped in :class:`envs.wrappers.EpisodeWrapper`
(1000-step time limit, auto-reset, termination kept apart from truncation).

Names:
  * the paper's six tasks ``ant``, ``halfcheetah``, ``hopper``, ``humanoid``,
    ``inverted_double_pendulum``, ``walker2d``: Gymnasium MuJoCo-v4 written on
    MJX (envs/gym_v4.py, docs/envs.md), with their Gymnasium ids as aliases
    (``Hopper-v4``...);
  * faster variants that are NOT v4-equivalent (``humanoid_fast``..., see
    ``envs.gym_v4.VARIANTS``);
  * Brax's stock envs as ``brax:<name>`` (``brax:humanoid``), and under their
    plain name where it does not collide with the above (``inverted_pendulum``).

The paper's tasks themselves are :data:`envs.tasks.TASKS`. Brax, MuJoCo and the
submodules load on first use, so that the registry reads without them.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import sys
import warnings

from .tasks import BRAX_PREFIX, GYM_PREFIX, TASKS, task_of  # noqa: F401

# The paper's MJX tasks under this project's names, with their Gymnasium ids.
PAPER_TASKS = {task.name: task.gym_id for task in TASKS.values() if not task.bridged}
_GYM_ALIASES = {gym_id.lower(): name for name, gym_id in PAPER_TASKS.items()}
# The paper's Box2D tasks have no JAX implementation: Gymnasium's own envs, stepped
# through the host-callback bridge (envs/gym_bridge.py) under their plain ids.
BRIDGED_TASKS = tuple(task.name for task in TASKS.values() if task.bridged)
_BRIDGED = {gym_id.lower(): gym_id for gym_id in BRIDGED_TASKS}
_SUBMODULES = ("gym_bridge", "gym_v4", "host_call", "quiet_import", "tasks", "wrappers")


def __getattr__(name):
    """The submodules and EpisodeWrapper, imported on first use (they import Brax and MuJoCo)."""
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    if name == "EpisodeWrapper":
        from .wrappers import EpisodeWrapper

        return EpisodeWrapper
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _brax():
    from .quiet_import import brax_envs

    return brax_envs()


def _own_tasks() -> dict:
    """This project's MJX tasks: name -> (class, physics-option overrides)."""
    from . import gym_v4

    tasks = {name: (cls, {}) for name, cls in gym_v4.TASKS.items()}
    tasks.update(gym_v4.VARIANTS)
    return tasks


def available() -> list[str]:
    """All names :func:`make` accepts (aliases excluded), sorted."""
    brax_names = set(_brax()._envs)
    own = set(_own_tasks())
    return sorted(own | (brax_names - own) | {BRAX_PREFIX + n for n in brax_names} | set(BRIDGED_TASKS))


def canonical_name(name: str) -> str:
    """Maps an alias (e.g. ``Hopper-v4``) to its env name; raises ValueError if unknown.

    ``gym:<id>`` names any registered Gymnasium env (run through the bridge).
    """
    key = name.lower()
    if key in _GYM_ALIASES:
        return _GYM_ALIASES[key]
    if key in _BRIDGED:
        return _BRIDGED[key]
    if name.startswith(GYM_PREFIX):
        from . import gym_bridge

        if gym_bridge.is_gym_id(name[len(GYM_PREFIX):]):
            return name
        raise ValueError(f"unknown Gymnasium env '{name[len(GYM_PREFIX):]}' (after '{GYM_PREFIX}'); "
                         "see gymnasium.envs.registry")
    if name in available():
        return name
    raise ValueError(f"unknown env '{name}'; accepted: {', '.join(available())}, or gym:<Gymnasium id>")


def is_host_env(name: str) -> bool:
    """Whether ``name`` (canonical) is stepped on the host by the Gymnasium bridge."""
    return name in BRIDGED_TASKS or name.startswith(GYM_PREFIX)


def make(name: str, episode_length: int = 1000, backend: str = "mjx", **kwargs):
    """Builds the env ``name`` wrapped with time limit and auto-reset.

    Args:
      name: an env name or alias (see :func:`available`).
      episode_length: time limit in env steps; reaching it is truncation.
      backend: Brax physics backend for Brax envs (``mjx`` by default); this
        project's tasks are MJX only.
      **kwargs: passed to the env constructor (for this project's tasks: the
        physics options ``solver``, ``iterations``, ``ls_iterations``,
        ``integrator``; ``use_contact_forces`` for ant; for Gymnasium envs
        ``callback="pure"`` makes the bridge vmappable, see envs/gym_bridge.py).
    """
    name = canonical_name(name)
    if is_host_env(name):
        from . import gym_bridge

        return gym_bridge.make(name.removeprefix(GYM_PREFIX), episode_length=episode_length, **kwargs)
    own = _own_tasks()
    with _quiet_construction():
        if name in own:
            if backend != "mjx":
                raise ValueError(f"env '{name}' is MJX only, got backend '{backend}'")
            cls, options = own[name]
            env = cls(**{**options, **kwargs})
        else:
            env = _brax().get_environment(name.removeprefix(BRAX_PREFIX), backend=backend, **kwargs)
    from .wrappers import EpisodeWrapper

    return EpisodeWrapper(env, episode_length=episode_length)


def batch_reset(env):
    """``reset(keys (B,)) -> State`` with leading axis B for ``env``.

    Envs written for one instance (MJX/Brax) are vmapped; an env that steps a
    whole batch itself (a host-callback bridge) provides ``batch_reset``.
    """
    import jax

    return env.batch_reset if hasattr(env, "batch_reset") else jax.vmap(env.reset)


def batch_step(env):
    """``step(states, actions (B, action_size)) -> State`` for a batch of ``env`` (see batch_reset)."""
    import jax

    return env.batch_step if hasattr(env, "batch_step") else jax.vmap(env.step)


@contextlib.contextmanager
def _quiet_construction():
    """Silences model-loading chatter: Brax's unmaintained-backend UserWarning and
    MuJoCo's compiler deprecation notes, which the C library writes straight to
    the stderr file descriptor. Errors still surface as Python exceptions."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull, warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            os.dup2(devnull.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


__all__ = [
    "BRAX_PREFIX", "BRIDGED_TASKS", "GYM_PREFIX", "PAPER_TASKS", "TASKS", "EpisodeWrapper", "available",
    "batch_reset", "batch_step", "canonical_name", "is_host_env", "make", "task_of",
]
