"""Brax imported quietly: mujoco.mjx prints "Failed to import warp" (its optional GPU backend)
on every first import on a CPU machine, noise for our users. Every module of envs that imports
Brax or MuJoCo calls :func:`brax_envs` first."""

from __future__ import annotations

import contextlib
import functools
import io


@functools.cache
def brax_envs():
    """The ``brax.envs`` module, imported (once) with its stdout chatter dropped."""
    with contextlib.redirect_stdout(io.StringIO()):
        from brax import envs
    return envs
