"""Run directory I/O: config.json, metrics.csv, checkpoints, learning-curve PNG.

A run directory holds:
  config.json     the resolved Config (every preset filled in)
  metrics.csv     one row per evaluation: env_steps, the evaluation's and the last chunk's
                  metrics, cumulative seconds (docs/usage.md#run-directory lists them)
  summary.json    final return, throughput, time split, compile times
  checkpoint.msgpack  the final TrainState (flax serialization)
  resume.npz      the whole loop state + progress, for --resume (stac_brax.run_state)
  learning_curve.png  eval return (+- std over eval episodes) against transitions
Every file is written to a temporary name and renamed, so a crash never
leaves a half-written file behind.
"""

from __future__ import annotations

import csv
import errno
import fcntl
import io
import json
import os
import shutil
import socket
import tempfile
import time
from pathlib import Path
from typing import Optional

import flax.serialization
import numpy as np

from stac_brax.config import Config, ConfigError


def default_run_dir(cfg: Config) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{cfg.env}-{cfg.algo}-seed{cfg.seed}-{stamp}"


def check_writable(path: Path, overwrite: bool = False) -> None:
    """Raises ConfigError if ``path`` exists (unless ``overwrite``, and then not while a live
    process writes it) or cannot be created."""
    path = Path(path)
    if path.exists():
        if overwrite:
            check_not_locked(path, "--overwrite")
        if not overwrite:
            raise ConfigError(f"output directory {path} already exists; choose another --out or pass --overwrite")
        if not path.is_dir():
            raise ConfigError(f"--out {path} is a file, not a directory")
        probe_writable(path.parent, f"output directory {path} cannot be replaced")
        return
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise ConfigError(f"output directory {path} cannot be created: {parent} is a file, not a directory")
    probe_writable(parent, f"output directory {path} cannot be created")


def claim_new_dir(run_dir: Path, overwrite: bool = False) -> None:
    """Makes the new run directory ``run_dir`` and locks it (:func:`lock`).

    Of several processes that start on one new directory at once, one gets it and the
    others are refused in one line; so is one that finds it laid out by another meanwhile."""
    run_dir = Path(run_dir)
    try:
        if overwrite and run_dir.exists():
            check_not_locked(run_dir, "--overwrite")
            shutil.rmtree(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"output directory {run_dir} cannot be created: {os_reason(err)}") from None
    lock(run_dir)
    if (run_dir / "config.json").exists():
        unlock(run_dir)
        raise ConfigError(f"output directory {run_dir} already exists (another process has just made it); "
                          "choose another --out or pass --overwrite")


def lay_out(run_dir: Path, cfg: Config, specs: list, overwrite: bool = False) -> None:
    """A new run directory (:func:`claim_new_dir`) with its config and, for a batch of several
    runs (``specs``: sweep.RunSpecs), one directory per run with that run's own config."""
    run_dir = Path(run_dir)
    claim_new_dir(run_dir, overwrite)
    write_json(run_dir / "config.json", cfg.to_dict())
    if len(specs) > 1:
        for spec in specs:
            (run_dir / spec.label).mkdir()
            write_json(run_dir / spec.label / "config.json", spec.config(cfg).to_dict())


def resume_path(run_dir: Path, worker: Optional[int] = None) -> Path:
    """Where a run, or worker ``worker`` of a ``--workers`` batch, keeps its resume checkpoint."""
    return Path(run_dir) / (RESUME_FILE if worker is None else f"worker{worker}.{RESUME_FILE}")


def probe_writable(directory: Path, what: str) -> None:
    """Raises ConfigError (``what``: the cause) unless a directory can be made in ``directory``.

    A real attempt, not ``os.access``: root passes every permission check, yet cannot write
    /proc, a read-only mount or a full disk."""
    try:
        os.rmdir(tempfile.mkdtemp(dir=directory, prefix=".stac-brax-probe."))
    except OSError as err:
        # An existing directory that answers "no such file" to a new entry is a virtual one (/proc, /sys).
        reason = "it does not take new files" if err.errno == errno.ENOENT else os_reason(err)
        raise ConfigError(f"{what}: {directory}: {reason}") from None


def os_reason(err: OSError) -> str:
    """An OSError's cause in words a user acts on (no space, permission, read-only...)."""
    reasons = {errno.ENOSPC: "no space left on the device", errno.EDQUOT: "disk quota exceeded",
               errno.EACCES: "permission denied", errno.EPERM: "permission denied",
               errno.EROFS: "read-only file system", errno.ENOENT: "no such file or directory",
               errno.ENOTDIR: "a part of the path is a file, not a directory", errno.EIO: "input/output error"}
    return reasons.get(err.errno, err.strerror or str(err))


def free_bytes(path: Path) -> int:
    """Free bytes on the file system that holds ``path`` (or would hold it: its nearest existing parent)."""
    path = Path(path).absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return shutil.disk_usage(path).free


def check_space(path: Path, checkpoint_bytes: int, twice: bool = True, announce: bool = True) -> None:
    """Refuses (ConfigError) a run whose checkpoint cannot fit once in the free space at ``path``;
    warns in one line (``announce``) where fewer than two fit: an atomic write holds the old and
    the new file at once. ``twice=False``: the old file is on disk already (a resume)."""
    free = free_bytes(path)
    need = f"a checkpoint needs about {_size(checkpoint_bytes)}, {_size(free)} is free at {path}"
    if checkpoint_bytes > free:
        raise ConfigError(f"not enough disk space: {need}; free space, choose another --out or lower --buffer_size")
    if twice and 2 * checkpoint_bytes > free and announce:
        print(f"warning: {need}: rewriting it needs room for two; the run may stop at a checkpoint "
              "(its previous one stays intact)", flush=True)


def resume_bytes(run_dir: Path) -> int:
    """Bytes of the resume files in ``run_dir`` (a batch's workers' too)."""
    return sum(p.stat().st_size for p in Path(run_dir).glob(f"*{RESUME_FILE}") if p.is_file())


def _size(n: int) -> str:
    return f"{n / 2**30:.2f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


class WriteFailed(Exception):
    """A run stopped because a file could not be written; the message says what is intact and what to do."""

    exit_code = 1


class Stopped(Exception):
    """A run stopped by a signal (Ctrl-C, SIGTERM); the message names its last checkpoint and the resume command."""

    def __init__(self, message: str, exit_code: int = 130):
        super().__init__(message)
        self.exit_code = exit_code


_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write(path: Path, write) -> None:
    """Calls ``write(f)`` on a temporary file in ``path``'s directory, then renames it to ``path``."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as err:
        err.filename = str(path)
        raise
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes files private; run files are ordinary files
        os.replace(tmp, path)
    except BaseException as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(err, OSError):  # a failed write() names no file: name the one the user knows
            err.filename = str(path)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Writes ``data`` to ``path`` via a temporary file in the same directory and a rename."""
    atomic_write(path, lambda f: f.write(data))


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def write_json(path: Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def write_metrics_csv(path: Path, rows: list[dict]) -> None:
    """Rewrites the whole metrics file (rows are few: one per evaluation)."""
    if not rows:
        return
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def _number(text: str):
    # Counts stay ints, so that a resumed run rewrites its earlier rows as they were written.
    try:
        return int(text)
    except ValueError:
        return float(text)


def read_metrics_csv(path: Path) -> list[dict]:
    """Rows of a metrics.csv, values as numbers (int where the text is an integer, else float)."""
    with open(path, newline="") as f:
        return [{k: _number(v) for k, v in row.items()} for row in csv.DictReader(f)]


def save_checkpoint(path: Path, state) -> None:
    atomic_write_bytes(path, flax.serialization.to_bytes(state))


def load_checkpoint(path: Path, template):
    """Restores a pytree saved by :func:`save_checkpoint` into the structure of ``template``."""
    return flax.serialization.from_bytes(template, Path(path).read_bytes())


def load_config(run_dir: Path) -> Config:
    """The stored Config of a run; ConfigError if config.json is unreadable."""
    path = Path(run_dir) / "config.json"
    try:
        return Config.from_dict(json.loads(path.read_text()))
    except (OSError, ValueError, TypeError) as err:
        raise ConfigError(f"{path} is not a readable run config ({type(err).__name__})") from None


def plot_learning_curve(rows: list[dict], path: Path, title: str) -> None:
    """Eval return with a +-std band (over eval episodes) against transitions."""
    # A bare Figure (no pyplot) renders off-screen without touching the global
    # backend, so a notebook's inline plots keep working after a run.
    from matplotlib.figure import Figure

    steps = np.array([r["env_steps"] for r in rows])
    mean = np.array([r["eval_return"] for r in rows])
    std = np.array([r["eval_return_std"] for r in rows])
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    ax.plot(steps, mean, label="eval return")
    ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
    ax.set_xlabel("transitions")
    ax.set_ylabel("episode return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    atomic_write_bytes(path, buf.getvalue())


# -- resumable run state ---------------------------------------------------------
# The whole LoopState (env states, replay buffer, networks, optimiser states, RNG
# keys) and the Python-side progress counters travel in ONE file, so a kill at
# any moment leaves either the previous complete state or the new one.

RESUME_FILE = "resume.npz"
LOCK_FILE = "lock"  # "<pid>@<host>" of the process writing the run directory


def lock_owner(run_dir: Path) -> Optional[tuple]:
    """``(pid, host)`` written in ``run_dir``'s lock, or None."""
    pid, _, host = (_read_text(Path(run_dir) / LOCK_FILE) or "").strip().partition("@")
    try:
        return int(pid), host
    except ValueError:
        return None


def alive(pid: int) -> bool:
    """Whether a process ``pid`` runs on this machine."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def check_not_locked(run_dir: Path, flag: str) -> None:
    """Refuses (one line, naming the owner) a run directory that another live process is writing."""
    path = Path(run_dir) / LOCK_FILE
    if _key(path) in _HELD:
        return
    owner = lock_owner(run_dir)
    if owner is not None:
        pid, host = owner
        if host != socket.gethostname():
            raise ConfigError(f"{flag} {run_dir}: in use by process {pid} on {host}; if it is gone, "
                              f"remove {path}")
        # A live pid alone refuses too: a writer of an earlier version holds no file lock.
        if pid != os.getpid() and alive(pid):
            raise _refusal(run_dir, flag)
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return  # no lock
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        raise _refusal(run_dir, flag) from None
    finally:
        os.close(fd)  # releases the shared lock taken to look


# Open lock files of this process, by path: a file lock lasts as long as its descriptor,
# and the OS drops it when the process ends, however it ends.
_HELD: dict = {}


def _key(path: Path) -> str:
    return os.path.realpath(path)


def _refusal(run_dir: Path, flag: str) -> ConfigError:
    owner = lock_owner(run_dir)
    if owner is not None and owner[0] != os.getpid():
        return ConfigError(f"{flag} {run_dir}: still being written by process {owner[0]}; stop it or wait for it to end")
    return ConfigError(f"{flag} {run_dir}: another process is starting on it; wait for it, or stop it")


def lock(run_dir: Path) -> None:
    """Marks ``run_dir`` as written by this process until :func:`unlock` or the process's end.

    An exclusive file lock (``flock``) on ``run_dir/lock``, which names the process: of several
    processes starting on one directory at once, one gets it and the others are refused. A lock
    left by a process that has ended is taken over, saying so; a live one's is refused.
    """
    path = Path(run_dir) / LOCK_FILE
    held = _HELD.get(_key(path))
    if held is not None:
        try:
            if os.stat(path).st_ino == os.fstat(held).st_ino:
                return
        except FileNotFoundError:
            pass
        os.close(_HELD.pop(_key(path)))  # its directory was removed and made again (--overwrite)
    check_not_locked(run_dir, "writing")
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        if not _flock_exclusive(fd):
            os.close(fd)
            raise _refusal(run_dir, "writing")
        try:
            current = os.stat(path).st_ino
        except FileNotFoundError:
            current = None
        if current == os.fstat(fd).st_ino:
            break
        os.close(fd)  # its owner removed that file on ending, after we opened it: lock the new one
    previous = lock_owner(run_dir)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}@{socket.gethostname()}\n".encode(), 0)
    _HELD[_key(path)] = fd
    if previous is not None and previous[0] != os.getpid():
        print(f"{run_dir}: taking over the lock of process {previous[0]}, which is gone", flush=True)


def _flock_exclusive(fd: int, seconds: float = 0.5) -> bool:
    """Takes an exclusive lock of ``fd``; False if another process holds it for ``seconds``
    (a writer holds it for good; :func:`check_not_locked` of another process only for a moment)."""
    deadline = time.monotonic() + seconds
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)


def _read_text(path: Path) -> Optional[str]:
    try:
        return path.read_text()
    except OSError:
        return None


def unlock(run_dir: Path) -> None:
    """Removes this process's lock from ``run_dir`` (another process's lock is left alone)."""
    path = Path(run_dir) / LOCK_FILE
    fd = _HELD.pop(_key(path), None)
    if fd is not None:
        path.unlink(missing_ok=True)  # while still locked, so no process locks the file being removed
        os.close(fd)
