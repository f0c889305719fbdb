"""Will it fit: the memory a run needs on its devices, against what they have free.

The host-memory check of one run's buffer, envs and evaluation batch is
``run_setup.check_memory``; this module has the per-device check of a batch split
over devices (``stac_brax.distributed``) and the byte counts both use.
"""

from __future__ import annotations

from typing import Sequence

import jax
import numpy as np

from stac_brax.config import ConfigError


def device_memory_bytes(device, sharing: int = 1) -> int:
    """Bytes free on ``device``: its allocator's limit minus what is in use, else host free memory.

    CPU devices report no memory stats; the host's free memory is then shared
    by the ``sharing`` local devices in use.
    """
    stats = None
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001 - backends without stats raise or return None
        stats = None
    if stats and stats.get("bytes_limit"):
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    return available_memory_bytes() // max(1, sharing)


def available_memory_bytes() -> int:
    """Free host memory (psutil), what the runner's and the devices' memory checks count against."""
    import psutil

    return int(psutil.virtual_memory().available)


def check_device_memory(bytes_per_run: int, num_runs: int, devices: Sequence, fraction: float = 0.8,
                        replicated: bool = False) -> None:
    """Refuses a batch whose share of runs would not fit in each device's memory.

    Each of the ``len(devices)`` devices holds ``num_runs / len(devices)`` runs
    of ``bytes_per_run`` bytes (loop state plus evaluation batch); with
    ``replicated`` (``--shard_envs``), all ``num_runs`` (counted whole: their
    buffers and networks are, and the env states are a small part).
    """
    devices = list(devices)
    runs_each = num_runs if replicated else num_runs // len(devices)
    need = runs_each * bytes_per_run
    local = [d for d in devices if d.process_index == jax.process_index()]
    if not local:
        return
    have = min(device_memory_bytes(d, sharing=len(local)) for d in local)
    if need > fraction * have:
        raise ConfigError(
            f"{num_runs} runs over {len(devices)} device{'s' if len(devices) > 1 else ''} "
            f"({devices[0].platform}): each device holds {runs_each} run{'s' if runs_each > 1 else ''} "
            f"and needs {need / 2**30:.2f} GiB for their loop states and eval batches, "
            f"but only {have / 2**30:.2f} GiB is free per device; lower --buffer_size, --seeds or the sweep, "
            "or add devices")


def tree_bytes(tree) -> int:
    """Bytes of a pytree of arrays or ShapeDtypeStructs (typed PRNG keys count their key data)."""
    total = 0
    for x in jax.tree_util.tree_leaves(tree):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            total += int(np.prod(x.shape)) * 8  # threefry: 2 x uint32 per key
        else:
            total += int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize
    return total


def bytes_per_run(cfg, state_shape, num_runs: int) -> int:
    """One run's device memory: its share of the batched loop state plus its evaluation batch.

    The eval batch keeps two env states and per-step reward, log-prob, mu and
    alive (float32) per episode, as ``run_setup.check_memory`` counts it.
    """
    per_env = tree_bytes(state_shape.env_state) // max(1, num_runs * cfg.num_envs)
    return tree_bytes(state_shape) // num_runs + cfg.eval_episodes * (2 * per_env + cfg.episode_length * 16)
