"""The environment layer: ``envs.make(name)`` returns a Brax-API env.

Every env returned here has ``reset(rng) -> State`` and
``step(state, action) -> State`` for ONE env (batch with ``jax.vmap``), actions
in [-1, 1]^action_size, and is wrapped in :class:`envs.wrappers.EpisodeWrapper`
(1000-step time limit, auto-reset, termination kept apart from truncation).

Names: the paper's six MuJoCo tasks (``ant``, ``halfcheetah``, ``hopper``,
``humanoid``, ``inverted_double_pendulum``, ``walker2d``), their Gymnasium ids
as aliases (``Hopper-v4``...), and any other Brax env name. For now the six
tasks are Brax's own MJX-backed envs.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import warnings

# mujoco.mjx prints "Failed to import warp" (its optional GPU backend) on every
# first import on a CPU machine; it is noise for our users, so import it quietly.
with contextlib.redirect_stdout(io.StringIO()):
    from brax import envs as _brax

import jax

from envs.wrappers import EpisodeWrapper

# The paper's tasks under this project's names, with their Gymnasium ids.
PAPER_TASKS = {
    "ant": "Ant-v4",
    "halfcheetah": "HalfCheetah-v4",
    "hopper": "Hopper-v4",
    "humanoid": "Humanoid-v4",
    "inverted_double_pendulum": "InvertedDoublePendulum-v4",
    "walker2d": "Walker2d-v4",
}
_GYM_ALIASES = {gym_id.lower(): name for name, gym_id in PAPER_TASKS.items()}


def available() -> list[str]:
    """All names :func:`make` accepts (aliases excluded), sorted."""
    return sorted(set(PAPER_TASKS) | set(_brax._envs))


def canonical_name(name: str) -> str:
    """Maps an alias (e.g. ``Hopper-v4``) to its env name; raises ValueError if unknown."""
    key = name.lower()
    if key in _GYM_ALIASES:
        return _GYM_ALIASES[key]
    if name in available():
        return name
    raise ValueError(f"unknown env '{name}'; accepted: {', '.join(available())}")


def make(name: str, episode_length: int = 1000, backend: str = "mjx", **kwargs):
    """Builds the env ``name`` wrapped with time limit and auto-reset.

    Args:
      name: an env name or alias (see :func:`available`).
      episode_length: time limit in env steps; reaching it is truncation.
      backend: Brax physics backend for Brax envs (``mjx`` by default).
      **kwargs: passed to the env constructor.
    """
    name = canonical_name(name)
    with _quiet_construction():
        env = _brax.get_environment(name, backend=backend, **kwargs)
    return EpisodeWrapper(env, episode_length=episode_length)


def batch_reset(env):
    """``reset(keys (B,)) -> State`` with leading axis B for ``env``.

    Envs written for one instance (MJX/Brax) are vmapped; an env that steps a
    whole batch itself (a host-callback bridge) provides ``batch_reset``.
    """
    return env.batch_reset if hasattr(env, "batch_reset") else jax.vmap(env.reset)


def batch_step(env):
    """``step(states, actions (B, action_size)) -> State`` for a batch of ``env`` (see batch_reset)."""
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


__all__ = ["PAPER_TASKS", "EpisodeWrapper", "available", "batch_reset", "batch_step", "canonical_name", "make"]
