"""The resume file: a whole loop state (any pytree) with the run's progress, saved and restored
by the key path of every leaf.

``save_run_state`` streams it leaf by leaf into an uncompressed ``.npz``;
``read_run_state`` reads its header, and ``restore_run_state`` puts its leaves into a
template's structure one at a time, refusing a file whose fields or shapes differ by
naming the field. Files of earlier versions (msgpack) are read too.
"""

from __future__ import annotations

import collections.abc
import json
import zipfile
from pathlib import Path
from typing import Optional

import flax.serialization
import jax
import numpy as np

from stac_brax.config import ConfigError
from stac_brax import run_io
from stac_brax.run_io import RESUME_FILE


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _keys_to_data(tree):
    return jax.tree_util.tree_map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def _named_leaves(tree) -> tuple:
    """``(names, leaves)`` of a pytree, typed PRNG keys as their data; names are key paths
    such as ``.train.critic_params['params']['Dense_0']['kernel']``."""
    flat, _ = jax.tree_util.tree_flatten_with_path(_keys_to_data(tree))
    return [jax.tree_util.keystr(path) for path, _ in flat], [leaf for _, leaf in flat]


def save_run_state(path: Path, loop_state, progress: dict, host_envs: Optional[bytes] = None) -> None:
    """Writes ``loop_state`` (any pytree, typed PRNG keys included) and ``progress`` atomically.

    The file is an uncompressed NumPy ``.npz`` (a zip of one ``.npy`` per leaf, plus
    ``state.json`` with the leaves' key paths and ``progress``), streamed leaf by
    leaf in 16 MiB pieces: saving needs no memory beyond the state itself, where
    one msgpack blob needed two more copies of it (a 5-seed humanoid buffer is
    4.6 GB). Leaves are stored by their key paths in the pytree, so a state whose
    structure has changed is refused naming the field; the structure itself
    comes back from the template given to :func:`load_run_state` (env states
    hold dataclasses that flax's state-dict serialization does not know). The
    msgpack file an earlier version left beside ``path`` is removed once this one
    is written. ``host_envs``: the bytes of envs stepped on the host
    (``GymBridge.host_state``), stored as one more member.
    """
    names, leaves = _named_leaves(loop_state)
    header = json.dumps({"names": names, "progress": progress}, default=_json_scalar)

    def write(f):
        with zipfile.ZipFile(f, "w", zipfile.ZIP_STORED, allowZip64=True) as z:
            z.writestr(STATE_MEMBER, header)
            if host_envs is not None:
                z.writestr(HOST_ENVS_MEMBER, host_envs)
            for i, leaf in enumerate(leaves):
                with z.open(f"leaf{i}.npy", "w", force_zip64=True) as member:
                    # np.asarray of a CPU array is a view, not a copy.
                    np.lib.format.write_array(member, np.asarray(jax.device_get(leaf)), allow_pickle=False)

    run_io.atomic_write(path, write)
    legacy = legacy_resume_path(Path(path))
    if legacy != Path(path):
        legacy.unlink(missing_ok=True)


STATE_MEMBER = "state.json"
HOST_ENVS_MEMBER = "host_envs.pickle"


def _json_scalar(x):
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


def legacy_resume_path(path: Path) -> Path:
    """The msgpack file an earlier version wrote in place of ``path`` (``resume.npz`` ->
    ``resume.msgpack``, ``worker0.resume.npz`` -> ``worker0.resume.msgpack``)."""
    return path.with_suffix(".msgpack") if path.suffix == ".npz" else path


def has_worker_resume_files(run_dir: Path) -> bool:
    """Whether ``run_dir`` holds resume files of ``--workers`` (``worker<i>.resume.npz`` or an
    earlier version's ``worker<i>.resume.msgpack``)."""
    return any(Path(run_dir).glob(f"worker*.{Path(RESUME_FILE).stem}.*"))


def existing_resume_path(path: Path) -> Optional[Path]:
    """``path`` if it is a file, else the earlier version's file in its place if that is, else None."""
    for candidate in (Path(path), legacy_resume_path(Path(path))):
        if candidate.is_file():
            return candidate
    return None


def _is_npz(path: Path) -> bool:
    """Whether ``path`` starts as a zip file does (a msgpack state starts with a map header)."""
    with open(path, "rb") as f:
        return f.read(4) == b"PK\x03\x04"


def read_run_state(path: Path) -> dict:
    """Reads and parses a file of :func:`save_run_state` (before anything is compiled).

    Of a ``.npz`` only the names, progress and each leaf's shape are read here;
    ``payload["leaves"]`` reads a leaf from the file when it is indexed, so that
    :func:`restore_run_state` holds one leaf at a time on the host. Where
    ``path`` is missing, reads the msgpack file an earlier version wrote in its
    place (all at once); files of earlier versions, whose leaves are numbered
    instead of named, are read too. ``payload["host_envs"]``: the bytes
    :func:`save_run_state` was given as ``host_envs``, or None. Raises
    ConfigError if the file is truncated or corrupt.
    """
    path = existing_resume_path(path) or Path(path)
    try:
        if _is_npz(path):
            with zipfile.ZipFile(path) as z:
                header = json.loads(z.read(STATE_MEMBER))
                host_envs = z.read(HOST_ENVS_MEMBER) if HOST_ENVS_MEMBER in z.namelist() else None
            names, progress = list(header["names"]), dict(header["progress"])
            leaves = _NpzLeaves(path, len(names))
        else:
            payload = flax.serialization.msgpack_restore(path.read_bytes())
            stored = payload["leaves"]
            names = list(payload["names"]) if "names" in payload else None
            leaves = [stored[n] for n in names] if names is not None else [stored[str(i)] for i in range(len(stored))]
            progress = dict(payload["progress"])
            host_envs = None
    except Exception as err:  # zip, msgpack, KeyError, ValueError: all mean "not a usable checkpoint"
        raise _corrupt(path, err) from None
    return {"leaves": leaves, "names": names, "progress": progress, "path": str(path), "host_envs": host_envs}


def _corrupt(path: Path, err: BaseException) -> ConfigError:
    return ConfigError(f"checkpoint {path} is corrupt or truncated ({type(err).__name__}); "
                       "start a new run or restore the file")


class _NpzLeaves(collections.abc.Sequence):
    """The leaves of a resume.npz, each read from the file when indexed; ``shapes`` from
    the ``.npy`` headers."""

    def __init__(self, path: Path, count: int):
        self.path = Path(path)
        self.shapes = []
        with zipfile.ZipFile(self.path) as z:
            for i in range(count):
                with z.open(f"leaf{i}.npy") as member:
                    version = np.lib.format.read_magic(member)
                    read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                                   else np.lib.format.read_array_header_2_0)
                    self.shapes.append(tuple(read_header(member)[0]))

    def __len__(self) -> int:
        return len(self.shapes)

    def __getitem__(self, i):
        if not 0 <= i < len(self):
            raise IndexError(i)  # ends iteration
        try:
            with zipfile.ZipFile(self.path) as z, z.open(f"leaf{i}.npy") as member:
                return np.lib.format.read_array(member, allow_pickle=False)  # in pieces, into one array
        except Exception as err:  # a CRC or zip error found now, when the leaf is read
            raise _corrupt(self.path, err) from None


def _mismatch(stored: list, expected: list) -> Optional[str]:
    """The first difference between a checkpoint's field names and this run's, in words."""
    stored_set, expected_set = set(stored), set(expected)
    for i in range(max(len(stored), len(expected))):
        want = expected[i] if i < len(expected) else None
        have = stored[i] if i < len(stored) else None
        if want == have:
            continue
        if want is not None and want not in stored_set:
            return f"this run has field {want}, which the checkpoint lacks"
        if have is not None and have not in expected_set:
            return f"the checkpoint has field {have}, which this run lacks"
        return f"its fields are in another order from {want}"
    return None


RELEASE_BYTES = 2**20  # smaller template arrays are kept: jit may hand back its inputs (hparams) as outputs


def restore_run_state(payload: dict, template, release_template: bool = False):
    """``(loop_state, progress)`` from :func:`read_run_state`'s payload, shaped like ``template``.

    Consumes the payload's leaves (each host copy is dropped once it is on the
    device). ``release_template``: free each of the template's arrays of at
    least 1 MiB before its stored value is put on the device, for a template
    made only to be replaced (it is unusable afterwards); a resume then holds
    the state about once, not twice. Raises ConfigError, naming the first
    field, if the stored fields or shapes do not fit the template.
    """
    raw, where = payload["leaves"], f"checkpoint {payload['path']} does not match this run"
    stored_shapes = getattr(raw, "shapes", None) or [np.shape(r) for r in raw]
    template_leaves, treedef = jax.tree_util.tree_flatten(template)
    names, data_leaves = _named_leaves(template)
    expected = [np.shape(x) for x in data_leaves]
    del data_leaves
    if payload.get("names") is not None:
        problem = _mismatch(payload["names"], names)
        if problem:
            raise ConfigError(f"{where}: {problem}; start a new run, or resume with the version that wrote it")
        for name, r, e in zip(names, stored_shapes, expected):
            if tuple(r) != tuple(e):
                raise ConfigError(f"{where}: field {name} has shape {tuple(r)} there, {tuple(e)} here "
                                  "(another env, batch, buffer, network or number of runs)")
    elif len(stored_shapes) != len(expected) or any(tuple(r) != tuple(e) for r, e in zip(stored_shapes, expected)):
        raise ConfigError(f"{where}'s configuration")

    def restore(i):
        t = template_leaves[i]
        impl = jax.random.key_impl(t) if _is_key(t) else None
        dtype = t.dtype
        # Released before its stored value is read: the host copy then takes the place it frees.
        if release_template and isinstance(t, jax.Array) and t.nbytes >= RELEASE_BYTES and not t.is_deleted():
            t.delete()
        r = raw[i]
        if isinstance(raw, list):
            raw[i] = None
        if impl is not None:
            return jax.random.wrap_key_data(np.asarray(r), impl=impl)
        # Waited for, so that the host copy is freed before the next leaf is read.
        return jax.block_until_ready(jax.numpy.asarray(r, dtype=dtype))

    state = jax.tree_util.tree_unflatten(treedef, [restore(i) for i in range(len(template_leaves))])
    return state, dict(payload["progress"])


def load_run_state(path: Path, template):
    """:func:`read_run_state` then :func:`restore_run_state`."""
    return restore_run_state(read_run_state(path), template)


def check_resumable(run_dir: Path, check_lock: bool = True) -> None:
    """Raises ConfigError unless ``run_dir`` is a run directory with a resume checkpoint (and,
    with ``check_lock``, one no live process is writing: with several processes only the lead checks)."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.json").is_file():
        raise ConfigError(f"--resume {run_dir}: not a run directory (no config.json)")
    if check_lock:
        run_io.check_not_locked(run_dir, "--resume")
    # A --workers batch keeps one resume file per worker (stac_brax.workers).
    if existing_resume_path(run_dir / RESUME_FILE) is None and not has_worker_resume_files(run_dir):
        raise ConfigError(f"--resume {run_dir}: no checkpoint to resume from ({RESUME_FILE} missing)")
