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

import contextlib
import itertools
import os
import sys
from typing import Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from stac_brax.config import ConfigError

AXIS = "runs"
ENV_AXIS = "envs"  # --shard_envs: one run's env batch

# Environment variables that, when set, make maybe_initialize() start jax.distributed.
COORDINATOR_ENV = "JAX_COORDINATOR_ADDRESS"
NUM_PROCESSES_ENV = "JAX_NUM_PROCESSES"
PROCESS_ID_ENV = "JAX_PROCESS_ID"
# Set to 1 to let jax auto-detect a cluster (SLURM, Open MPI, TPU pods, ...).
AUTO_ENV = "STAC_BRAX_DISTRIBUTED"


# -- the mesh -------------------------------------------------------------------------

def devices_for(num_runs: int, num_devices: int, num_processes: int = 1) -> int:
    """The largest device count <= ``num_devices`` that divides ``num_runs`` (equal blocks of runs).

    With several processes the count must also be a multiple of ``num_processes``
    (every process then holds the same number of the mesh's devices); if none
    is, 1: each process then trains the whole batch on one of its own devices.
    """
    counts = [d for d in range(1, max(1, min(num_runs, num_devices)) + 1)
              if num_runs % d == 0 and (d % num_processes == 0 or d == 1)]
    return max(counts)


def _mesh_devices(devices: Sequence, d: int) -> list:
    """``d`` of ``devices``, the same number from every process, process by process."""
    by_process: dict = {}
    for device in devices:
        by_process.setdefault(device.process_index, []).append(device)
    each = d // len(by_process)
    return [device for p in sorted(by_process) for device in by_process[p][:each]]


def _block_mesh(size: int, devices: Optional[Sequence], axis: str):
    """``(mesh or None, d, devices, processes)``: the most devices ``d`` that split ``size``
    into equal blocks (:func:`devices_for`), as a 1-D mesh named ``axis``; None when ``d == 1``."""
    devices = list(jax.devices() if devices is None else devices)
    processes = len({device.process_index for device in devices})
    d = devices_for(size, len(devices), processes)
    mesh = None if d == 1 else Mesh(np.asarray(_mesh_devices(devices, d)), (axis,))
    return mesh, d, devices, processes


def run_mesh(num_runs: int, devices: Optional[Sequence] = None, note=True):
    """``(mesh, devices_used)``: a 1-D mesh named ("runs",) over the devices the run axis uses.

    Uses the largest number ``d`` of ``devices`` (default ``jax.devices()``,
    every device of every process) that divides ``num_runs`` (and, with
    several processes, is a multiple of the process count, taking as many
    devices from each process), so each device holds ``num_runs / d`` runs.
    ``mesh`` is None when ``d == 1``: the batch then compiles to the unsharded
    program, on this process's first device. With ``note``, a batch that
    leaves devices idle says so on stderr.
    """
    mesh, d, devices, processes = _block_mesh(num_runs, devices, AXIS)
    if note and num_runs > 1 and d < len(devices):
        where = (f"{len(devices)} devices" if processes == 1 else
                 f"{len(devices)} devices of {processes} processes")
        each = f"{num_runs // d} runs each" + (", every process training the whole batch"
                                              if processes > 1 and d == 1 else "")
        multiple = len(devices) if processes == 1 else f"{processes} (the process count)"
        print(f"note: {num_runs} runs over {where}: using {d} device{'s' if d > 1 else ''} "
              f"({each}), since the runs split into equal blocks; "
              f"a run count divisible by {multiple} uses {'them all' if processes == 1 else 'every process'}",
              file=sys.stderr, flush=True)
    return mesh, d


def env_mesh(num_envs: int, devices: Optional[Sequence] = None, note=True):
    """``(mesh, devices_used)``: a 1-D mesh named ("envs",) for one run's env batch (``--shard_envs``).

    As :func:`run_mesh`, with the env batch in place of the runs: the most
    devices that divide ``num_envs``; ``mesh`` None when that is 1.
    """
    mesh, d, devices, processes = _block_mesh(num_envs, devices, ENV_AXIS)
    if note and d < len(devices):
        print(f"note: --shard_envs: {num_envs} envs over {len(devices)} devices: using {d} "
              f"device{'s' if d > 1 else ''} ({num_envs // d} envs each), since the envs split into equal "
              f"blocks; a --num_envs divisible by {len(devices) if processes == 1 else processes} uses "
              f"{'them all' if processes == 1 else 'every process'}", file=sys.stderr, flush=True)
    return mesh, d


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


def _is_key(x) -> bool:
    return jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def to_global(x, sharding):
    """``x`` placed by ``sharding``, which may span other processes' devices (several processes).

    ``jax.device_put`` refuses, when the target spans other processes' devices,
    an array committed to a local device, and a typed key array whose sharding
    differs from the target only in how it is written (``P("runs", None)`` for
    ``P("runs")``). Every process holds the whole value of a local argument
    here (same keys, same restored checkpoint), so each builds its own shards
    of it; a global array already placed equivalently is passed as it is.
    """
    if not isinstance(sharding, jax.sharding.Sharding) or sharding.is_fully_addressable:
        return jax.device_put(x, sharding)
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        if x.sharding.is_equivalent_to(sharding, x.ndim):
            return x
        if _is_key(x):
            return jax.random.wrap_key_data(jax.device_put(jax.random.key_data(x), sharding),
                                            impl=jax.random.key_impl(x))
        return jax.device_put(x, sharding)
    if isinstance(x, jax.Array) and _is_key(x):
        return jax.random.wrap_key_data(to_global(jax.random.key_data(x), sharding), impl=jax.random.key_impl(x))
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


class Placed:
    """A compiled program whose arguments are first put where it expects them.

    ``jax.device_put`` of an array already placed so is free; arguments made
    on one device (keys, hparams, a restored checkpoint) move to their shards
    (with several processes through :func:`to_global`).
    """

    def __init__(self, compiled, in_shardings):
        self.compiled, self.in_shardings = compiled, in_shardings

    def __call__(self, *args):
        if jax.process_count() > 1:
            return self.compiled(*jax.tree_util.tree_map(to_global, args, self.in_shardings))
        return self.compiled(*jax.device_put(args, self.in_shardings))

    def __getattr__(self, name):  # cost_analysis(), as_text(), ... of the compiled program
        return getattr(self.compiled, name)


def compile_sharded(init_fn, chunk_fn, evaluate_fn, key, hparams, state_shape, mesh: Mesh):
    """jit + lower + compile the batched init, chunk and evaluate with the run axis over ``mesh``.

    ``state_shape``: ``jax.eval_shape(init_fn, key, hparams)``. Returns ``(init, chunk,
    evaluate)``; each program accepts arguments placed anywhere (see :class:`Placed`) and
    returns sharded arrays.
    """
    return _compile_placed(init_fn, chunk_fn, evaluate_fn, key, hparams, state_shape,
                           state_shardings(mesh, state_shape), run_sharding(mesh))


def _compile_placed(init_fn, chunk_fn, evaluate_fn, key, hparams, state_shape, state_sh, arg_sh):
    """The three programs with the loop state in ``state_sh`` and the key, every hparams leaf
    and the chunk's and evaluation's metrics in ``arg_sh``; waits until every process compiled."""
    hp = jax.tree_util.tree_map(lambda _: arg_sh, hparams)
    init_in = (arg_sh, hp)
    init = jax.jit(init_fn, in_shardings=init_in, out_shardings=state_sh).lower(key, hparams).compile()
    chunk = jax.jit(chunk_fn, in_shardings=(state_sh,), out_shardings=(state_sh, arg_sh),
                    donate_argnums=0).lower(state_shape).compile()
    eval_in = (state_sh.train, arg_sh, state_sh.hparams)
    evaluate = jax.jit(evaluate_fn, in_shardings=eval_in, out_shardings=arg_sh).lower(
        state_shape.train, key, state_shape.hparams).compile()
    barrier("compiled")  # several processes: all compiled before the first program spans them
    return Placed(init, init_in), Placed(chunk, (state_sh,)), Placed(evaluate, eval_in)


def env_state_shardings(mesh: Mesh, state, num_envs: int):
    """Shardings for one run's LoopState (or its shape) under ``--shard_envs``.

    Env-state leaves (leading axis ``num_envs``) split over the mesh's "envs"
    axis; the replay buffer, networks, optimiser states, hyperparameters, key
    and step counter replicated: each device steps its envs and acts for them,
    their transitions are all-gathered into every device's whole buffer, and
    every device runs the same updates.
    """
    whole, split = replicated(mesh), NamedSharding(mesh, P(ENV_AXIS))
    env = jax.tree_util.tree_map(lambda x: split if x.ndim and x.shape[0] == num_envs else whole, state.env_state)
    return jax.tree_util.tree_map(lambda _: whole, state.replace(env_state=None)).replace(env_state=env)


def compile_env_sharded(init_fn, chunk_fn, evaluate_fn, key, hparams, state_shape, mesh: Mesh, num_envs: int):
    """jit + lower + compile one run's init, chunk and evaluate with its env batch over ``mesh``.

    ``state_shape`` as for :func:`compile_sharded`. Returns ``(init, chunk, evaluate)`` (see
    :class:`Placed`). Evaluation runs whole on every device (its envs are made inside the program).
    """
    return _compile_placed(init_fn, chunk_fn, evaluate_fn, key, hparams, state_shape,
                           env_state_shardings(mesh, state_shape, num_envs), replicated(mesh))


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


# How long a process waits for the others at a barrier or for the lead's word:
# long enough for the slowest process to compile (each compiles on its own).
WAIT_SECONDS = 3600
_waits = itertools.count()


def _client():
    """This process's client of the jax.distributed coordination service (the one jax's own
    multi-process utilities use)."""
    from jax._src import distributed as jax_distributed

    return jax_distributed.global_state.client


def barrier(name: str) -> None:
    """Waits until every process reaches this point (a no-op on one process).

    Uses the coordination service's barrier (no device computation, timeout
    WAIT_SECONDS). Called after compiling, so that the first program run over
    every process's devices finds all of them there: on CPU the cross-process
    (Gloo) context is set up at that first run and gives up after 30 s
    ("Gloo context initialization failed: DEADLINE_EXCEEDED: GetKeyValue()
    timed out"), less than one process may still spend compiling.
    """
    if jax.process_count() == 1:
        return
    _client().wait_at_barrier(f"stac_brax/{name}/{next(_waits)}", WAIT_SECONDS * 1000)


def on_lead(check) -> None:
    """Runs ``check()`` (which may raise ConfigError) in process 0; every process then raises or not alike.

    With several processes the lead's outcome and message go to the others
    through the coordination service's key-value store, so no process goes
    on to compile while another has quit.
    """
    error = None
    if is_lead():
        try:
            check()
        except ConfigError as err:
            error = err
    if jax.process_count() > 1:
        key = f"stac_brax/on_lead/{next(_waits)}"
        if is_lead():
            _client().key_value_set(key, "" if error is None else "error:" + str(error))
        else:
            word = _client().blocking_key_value_get(key, WAIT_SECONDS * 1000)
            if word.startswith("error:"):
                error = ConfigError(word[len("error:"):] + " (checked by process 0)")
    if error is not None:
        raise error


@contextlib.contextmanager
def local_devices_first():
    """Within it, ``jax.devices()`` lists only this process's devices (a no-op on one process).

    Libraries that place arrays on ``jax.devices()[0]`` (mujoco-mjx's
    ``put_model``/``put_data`` without a ``device``, through brax's
    ``mjcf.load_model``) would otherwise put every process's env model on
    process 0's first device: in the other processes those arrays hold no
    data, and jit refuses to close over them ("Closing over jax.Array that
    spans non-addressable (non process local) devices is not allowed").
    The envs are built inside this context.
    """
    if jax.process_count() == 1:
        yield
        return
    global_devices = jax.devices
    jax.devices = lambda backend=None: jax.local_devices(backend=backend)
    try:
        yield
    finally:
        jax.devices = global_devices


def _gathered(tree):
    """Every leaf of ``tree`` replicated on its mesh, typed keys as their key data (one program)."""
    return [jax.random.key_data(x) if _is_key(x) else x for x in tree]


def host_view(tree):
    """``tree`` readable in this process: itself on one host, else gathered from every process.

    With several processes a sharded array is not fully addressable; such
    leaves are all-gathered by one jitted identity with replicated output
    shardings (a collective: every process must call this at the same point)
    and come back as numpy arrays, typed PRNG keys as keys on this process's
    device. Leaves of this process alone are returned as they are.
    """
    if jax.process_count() == 1:
        return tree
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    spread = [i for i, x in enumerate(leaves) if isinstance(x, jax.Array) and not x.is_fully_addressable]
    named = [i for i in spread if isinstance(leaves[i].sharding, NamedSharding)]
    if named:
        arrays = [leaves[i] for i in named]
        gathered = jax.jit(_gathered, out_shardings=[x.sharding.update(spec=P()) for x in arrays])(arrays)
        for i, x, g in zip(named, arrays, gathered):
            host = np.asarray(g.addressable_data(0))
            leaves[i] = jax.random.wrap_key_data(host, impl=jax.random.key_impl(x)) if _is_key(x) else host
    from jax.experimental import multihost_utils

    for i in [i for i in spread if i not in named]:  # other shardings, one leaf at a time
        x = leaves[i]
        if _is_key(x):
            host = multihost_utils.process_allgather(jax.random.key_data(x), tiled=True)
            leaves[i] = jax.random.wrap_key_data(host, impl=jax.random.key_impl(x))
        else:
            leaves[i] = multihost_utils.process_allgather(x, tiled=True)
    return jax.tree_util.tree_unflatten(treedef, leaves)
