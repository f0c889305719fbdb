"""The run axis of a batch spread over every JAX device, with JAX's own sharding.

A batch of runs (``--seeds``/``--sweep``) is one vmapped program over a leading
run axis, and vmapped runs never talk to each other. So the batch splits over
devices with no change to the program: the runner jits init, chunk and
evaluate with ``in_shardings``/``out_shardings`` that place every leaf with
the run axis as ``NamedSharding(mesh, P("runs"))`` (runs split into equal
blocks, one per device) and the shared ``env_steps`` counter replicated.
XLA's SPMD partitioner then runs each device's runs locally; the only
communication is none (the replicated counter is computed identically
everywhere). The same code runs over CPU host devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=N``), GPUs and TPUs, and,
after :func:`maybe_initialize`, over the devices of several hosts.

See docs/distributed.md.
"""

from __future__ import annotations

import os
import sys
from typing import Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from stac_brax.config import ConfigError

AXIS = "runs"

# Environment variables that, when set, make maybe_initialize() start jax.distributed.
COORDINATOR_ENV = "JAX_COORDINATOR_ADDRESS"
NUM_PROCESSES_ENV = "JAX_NUM_PROCESSES"
PROCESS_ID_ENV = "JAX_PROCESS_ID"
# Set to 1 to let jax auto-detect a cluster (SLURM, Open MPI, TPU pods, ...).
AUTO_ENV = "STAC_BRAX_DISTRIBUTED"


# -- the mesh -------------------------------------------------------------------------

def devices_for(num_runs: int, num_devices: int) -> int:
    """The largest device count <= ``num_devices`` that divides ``num_runs`` (equal blocks of runs)."""
    return max(d for d in range(1, max(1, min(num_runs, num_devices)) + 1) if num_runs % d == 0)


def run_mesh(num_runs: int, devices: Optional[Sequence] = None, note=True):
    """``(mesh, devices_used)``: a 1-D mesh named ("runs",) over the devices the run axis uses.

    Uses the largest number ``d`` of ``devices`` (default ``jax.devices()``,
    every device of every process) that divides ``num_runs``, so each device
    holds ``num_runs / d`` runs. ``mesh`` is None when ``d == 1``: the batch
    then compiles to the unsharded program. With ``note``, a batch that leaves
    devices idle says so on stderr.
    """
    devices = list(jax.devices() if devices is None else devices)
    d = devices_for(num_runs, len(devices))
    if note and num_runs > 1 and d < len(devices):
        print(f"note: {num_runs} runs over {len(devices)} devices: using {d} device{'s' if d > 1 else ''} "
              f"({num_runs // d} runs each), since the runs split into equal blocks; "
              f"a run count divisible by {len(devices)} uses them all", file=sys.stderr, flush=True)
    if d == 1:
        return None, 1
    return Mesh(np.asarray(devices[:d]), (AXIS,)), d


def run_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (run) axis split over the mesh, the rest of each array whole."""
    return NamedSharding(mesh, P(AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def state_shardings(mesh: Mesh, state):
    """Shardings for a batched LoopState (or its shape): run axis split, ``env_steps`` replicated."""
    per_run = run_sharding(mesh)
    shardings = jax.tree_util.tree_map(lambda _: per_run, state.replace(env_steps=None))
    return shardings.replace(env_steps=replicated(mesh))


class Placed:
    """A compiled program whose arguments are first put where it expects them.

    ``jax.device_put`` of an array already placed so is free; arguments made
    on one device (keys, hparams, a restored checkpoint) move to their shards.
    """

    def __init__(self, compiled, in_shardings):
        self.compiled, self.in_shardings = compiled, in_shardings

    def __call__(self, *args):
        return self.compiled(*jax.device_put(args, self.in_shardings))

    def __getattr__(self, name):  # cost_analysis(), as_text(), ... of the compiled program
        return getattr(self.compiled, name)


def compile_sharded(init_fn, chunk_fn, evaluate_fn, key, hparams, mesh: Mesh):
    """jit + lower + compile the batched init, chunk and evaluate with the run axis over ``mesh``.

    Returns ``(init, chunk, evaluate, state_shape)``; each program accepts
    arguments placed anywhere (see :class:`Placed`) and returns sharded arrays.
    """
    per_run, hp = run_sharding(mesh), jax.tree_util.tree_map(lambda _: run_sharding(mesh), hparams)
    state_shape = jax.eval_shape(init_fn, key, hparams)
    state_sh = state_shardings(mesh, state_shape)
    init_in = (per_run, hp)
    init = jax.jit(init_fn, in_shardings=init_in, out_shardings=state_sh).lower(key, hparams).compile()
    chunk = jax.jit(chunk_fn, in_shardings=(state_sh,), out_shardings=(state_sh, per_run),
                    donate_argnums=0).lower(state_shape).compile()
    eval_in = (state_sh.train, per_run, state_sh.hparams)
    evaluate = jax.jit(evaluate_fn, in_shardings=eval_in, out_shardings=per_run).lower(
        state_shape.train, key, state_shape.hparams).compile()
    return Placed(init, init_in), Placed(chunk, (state_sh,)), Placed(evaluate, eval_in), state_shape


# -- memory -----------------------------------------------------------------------------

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
    from stac_brax import runner

    return runner.available_memory_bytes() // max(1, sharing)


def check_device_memory(bytes_per_run: int, num_runs: int, devices: Sequence, fraction: float = 0.8) -> None:
    """Refuses a batch whose share of runs would not fit in each device's memory.

    Each of the ``len(devices)`` devices holds ``num_runs / len(devices)`` runs
    of ``bytes_per_run`` bytes (loop state plus evaluation batch).
    """
    devices = list(devices)
    runs_each = num_runs // len(devices)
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


# -- several hosts --------------------------------------------------------------------

def maybe_initialize() -> bool:
    """Starts ``jax.distributed`` when this process is one of several; True if it did.

    Starts it when ``JAX_COORDINATOR_ADDRESS`` is set (with ``JAX_NUM_PROCESSES``
    and ``JAX_PROCESS_ID``, read by jax itself), or when ``STAC_BRAX_DISTRIBUTED=1``
    (jax then detects SLURM, Open MPI or a TPU pod). Call it before anything
    touches a device. A no-op on a single host.
    """
    if os.environ.get(COORDINATOR_ENV):
        jax.distributed.initialize(
            coordinator_address=os.environ[COORDINATOR_ENV],
            num_processes=int(os.environ[NUM_PROCESSES_ENV]) if os.environ.get(NUM_PROCESSES_ENV) else None,
            process_id=int(os.environ[PROCESS_ID_ENV]) if os.environ.get(PROCESS_ID_ENV) else None)
        return True
    if os.environ.get(AUTO_ENV) == "1":
        jax.distributed.initialize()
        return True
    return False


def is_lead() -> bool:
    """True in the process that writes files (process 0; the only process on one host)."""
    return jax.process_index() == 0


def host_view(tree):
    """``tree`` readable in this process: itself on one host, else gathered from every process.

    With several processes a sharded array is not fully addressable, so it is
    gathered with ``process_allgather`` (a collective: every process must call
    this at the same point). Typed PRNG keys travel as their key data.
    """
    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils

    def gather(x):
        if not isinstance(x, jax.Array):
            return x
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            data = multihost_utils.process_allgather(jax.random.key_data(x), tiled=True)
            return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
        return multihost_utils.process_allgather(x, tiled=True)

    return jax.tree_util.tree_map(gather, tree)


def bytes_per_run(cfg, state_shape, num_runs: int) -> int:
    """One run's device memory: its share of the batched loop state plus its evaluation batch.

    The eval batch keeps two env states and per-step reward, log-prob, mu and
    alive (float32) per episode, as ``runner.check_memory`` counts it.
    """
    per_env = tree_bytes(state_shape.env_state) // max(1, num_runs * cfg.num_envs)
    return tree_bytes(state_shape) // num_runs + cfg.eval_episodes * (2 * per_env + cfg.episode_length * 16)
