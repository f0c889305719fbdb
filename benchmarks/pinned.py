"""Runs a queue of train.py processes, one pinned to each core at a time, at low priority.

Two single-threaded programs pinned one per core train at nearly twice the rate
of one program over both cores (docs/performance.md), so long batches of
independent runs go through this queue: each job gets the next free core, with
XLA's CPU backend single-threaded and the process (every thread it starts
inherits it) at ``nice``. A queue of batches that each spread over every core
(``train.py --workers``) goes through :func:`launch_overlapped` instead, which
starts the next batch as soon as one of the current batch's workers ends.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Optional

from stac_brax.workers import usable_cores, xla_flags_for

SINGLE_THREAD = xla_flags_for(1)  # the flags train.py --workers gives a one-core worker


def trainer_import_error(root: Path) -> Optional[str]:
    """Why train.py, started from ``root``, cannot import the trainer, or None when it can.

    train.py finds stac_brax in its own folder but stac_brax.envs through the installed
    package, so an editable install that points at another checkout breaks every job of a
    queue at its first import; this finds that in seconds, before any job starts.
    """
    check = subprocess.run([sys.executable, "-c", "import stac_brax.runner"], cwd=root,
                           capture_output=True, text=True)
    if check.returncode == 0:
        return None
    lines = check.stderr.strip().splitlines()
    return (f"train.py cannot import the trainer from {root}: {lines[-1] if lines else 'exit ' + str(check.returncode)}"
            f"; `pip install -e {root}` installs this checkout")


def launch_all(jobs: list, cores: list, nice: int, poll_seconds: float = 5.0,
               on_exit: Optional[Callable[[Path, int], None]] = None, at_once: Optional[int] = None,
               rotate_seconds: float = 20.0) -> dict:
    """Runs ``(command, log path)`` jobs, one per entry of ``cores`` at a time, each pinned to it.

    ``jobs``: any iterable, read one job at a time as a core frees (a generator may decide the
    next job then). ``cores``: core ids, or core lists as ``taskset -c`` takes them (``"0,1"``)
    for a job that spreads over several cores. ``on_exit(log path, exit code)`` is called as
    each job ends.

    ``at_once``: this many jobs at once over the single cores ``cores``, more jobs than cores
    (3 seeds on 2 cores end together). Each job starts pinned to one core, because XLA sizes its
    thread pool by the cores a process starts on and a seed's numbers depend on that pool: a
    humanoid seed started on one core repeated an earlier one-core run bit for bit, started on
    two it did not (at the same rate). Every ``rotate_seconds`` the jobs move round the cores,
    so that each shares a core equally often.

    Output of each job is appended to its log. Returns ``{log path: exit code}``; a failed job
    is reported on one line and the queue goes on.
    """
    slots = list(cores) if at_once is None else [cores[i % len(cores)] for i in range(at_once)]
    pending, free, running, codes = iter(jobs), list(range(len(slots))), {}, {}  # slot index -> job
    env = dict(os.environ, XLA_FLAGS=SINGLE_THREAD)
    more, turn, rotated = True, 0, time.monotonic()
    while more or running:
        while more and free:
            job = next(pending, None)
            if job is None:
                more = False
                break
            slot = free.pop(0)
            command, log = job
            print(f"core {slots[slot]}: {' '.join(str(c) for c in command[1:])}", flush=True)
            Path(log).parent.mkdir(parents=True, exist_ok=True)
            with open(log, "a") as out:
                proc = subprocess.Popen(["taskset", "-c", str(slots[slot]), "nice", "-n", str(nice),
                                         *map(str, command)], stdout=out, stderr=subprocess.STDOUT, env=env)
            running[slot] = (proc, log)
        if not running:
            break
        time.sleep(poll_seconds)
        for slot, (proc, log) in list(running.items()):
            if proc.poll() is not None:
                if proc.returncode != 0:
                    print(f"core {slots[slot]}: exit {proc.returncode}; see {log}", flush=True)
                codes[str(log)] = proc.returncode
                del running[slot]
                free.append(slot)
                if on_exit is not None:
                    on_exit(Path(log), proc.returncode)
        if at_once is not None and time.monotonic() - rotated >= rotate_seconds:
            turn, rotated = turn + 1, time.monotonic()
            _rotate([proc.pid for _, (proc, _) in sorted(running.items())], cores, turn)
    return codes


def _rotate(pids: list, cores: list, turn: int) -> None:
    """Pins the k-th of ``pids`` to ``cores[((k + turn) % len(pids)) % len(cores)]``: with no more
    processes than cores each has its own; with more, each in turn has a core to itself."""
    for k, pid in enumerate(pids):
        _place(pid, cores[((k + turn) % len(pids)) % len(cores)], idle=False)


WORKER_MODULE = "stac_brax.workers"  # what train.py --workers runs in each worker process
ALL_CORES = -1  # the core of a job without workers: it holds every core


@dataclasses.dataclass
class _Batch:
    workers: dict  # live worker pid -> the core it is pinned to
    proc: Optional[subprocess.Popen] = None  # None for a job another command started
    log: Optional[Path] = None


def launch_overlapped(jobs: list, cores: list, nice: int, running_elsewhere: tuple = (),
                      poll_seconds: float = 5.0, start_seconds: float = 60.0) -> dict:
    """Runs ``(command, log path)`` jobs that each start one worker process per core
    (``train.py --workers len(cores)``), the next job starting as soon as a core is free.

    Five seeds over two workers split 3 + 2, so a batch's second worker ends about a third of
    the batch before its first, and its core would idle. Here the next job starts then: its
    first (largest) workers go to the free cores, its others to busy cores, where they run at
    SCHED_IDLE until a core is free for them, and then at ``nice``. Linux weighs SCHED_IDLE at 3
    against 15 for nice 19, so beside a nice-19 worker such a worker gets about a sixth of the
    core (measured: 16%) and the earlier job most of it. Without the right to leave SCHED_IDLE
    (:func:`can_yield`) they run at ``nice`` throughout, sharing the core evenly. At most ``len(cores)`` jobs run at once. Every poll re-applies each worker's core and
    priority to all of its threads, so threads XLA starts later follow.

    A job's workers are the child processes that run :data:`WORKER_MODULE`, in the order it
    started them (train.py starts worker 0, the largest share, first); a job that starts none
    within ``start_seconds`` (a resumed single-process batch) holds every core until it ends.
    ``running_elsewhere``: pids of such jobs that another command started; their workers (or
    they, if pinned to one core) hold their cores as earlier jobs, and are left as they are.
    Returns ``{log path: exit code}`` of ``jobs``; a failed job is reported on one line and the
    queue goes on.
    """
    running = [_Batch(_workers_of(pid)) for pid in running_elsewhere]
    jobs, codes, yielding = list(jobs), {}, can_yield(nice)
    env = dict(os.environ, XLA_FLAGS=SINGLE_THREAD)
    all_cores = ",".join(map(str, cores))
    while jobs or any(batch.proc for batch in running):
        for batch in running:
            batch.workers = {pid: core for pid, core in batch.workers.items() if _alive(pid)}
        running = [batch for batch in running if batch.workers or batch.proc]
        _move_to_free_cores(running, cores)
        free = [core for core in cores if core not in _held(running, cores)]
        if jobs and free and len(running) < len(cores):
            command, log = jobs.pop(0)
            print(f"cores {all_cores}: {' '.join(str(c) for c in command[1:])}", flush=True)
            Path(log).parent.mkdir(parents=True, exist_ok=True)
            with open(log, "a") as out:
                proc = subprocess.Popen(["taskset", "-c", all_cores, "nice", "-n", str(nice), *map(str, command)],
                                        stdout=out, stderr=subprocess.STDOUT, env=env)
            workers = _wait_for_workers(proc, start_seconds)
            order = free + _held(running, cores)  # then the busy cores, in the order their jobs started
            running.append(_Batch({pid: order[i % len(order)] for i, pid in enumerate(workers)}
                                  or {proc.pid: ALL_CORES}, proc, Path(log)))
            continue
        for i, batch in enumerate(running):
            if batch.proc is not None:
                earlier = _held(running[:i], cores)
                for pid, core in batch.workers.items():
                    if core != ALL_CORES:
                        _place(pid, core, idle=yielding and core in earlier)
        time.sleep(poll_seconds)
        for batch in [b for b in running if b.proc is not None and b.proc.poll() is not None]:
            if batch.proc.returncode != 0:
                print(f"exit {batch.proc.returncode}; see {batch.log}", flush=True)
            codes[str(batch.log)] = batch.proc.returncode
            running.remove(batch)
    return codes


def can_yield(nice: int) -> bool:
    """Whether this process may put a thread at SCHED_IDLE and take it back to SCHED_OTHER at
    ``nice``: root, or an RLIMIT_NICE that allows ``nice`` (Linux refuses the way back otherwise)."""
    import resource

    return os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_NICE)[0] >= 20 - nice


def _workers_of(pid: int) -> dict:
    """``{pid: core}`` of a running job's workers that are pinned to one core each; the job
    itself if it runs alone on one core; empty for anything else (a pid now used by another
    program holds no core)."""
    pinned = {child: _pinned_core(child) for child in _children(pid)}
    pinned = pinned or ({pid: _pinned_core(pid)} if "train.py" in _cmdline(pid) else {})
    return {p: core for p, core in pinned.items() if core is not None}


def _move_to_free_cores(batches: list, cores: list) -> None:
    """Moves a worker that shares a core with an earlier job's to a core that nobody uses."""
    for i, batch in enumerate(batches):
        if batch.proc is None:
            continue
        for pid, core in batch.workers.items():
            free = [c for c in cores if c not in _held(batches, cores)]
            if free and core != ALL_CORES and core in _held(batches[:i], cores):
                batch.workers[pid] = free[0]


def _pinned_core(pid: int) -> Optional[int]:
    """The one core ``pid`` is pinned to, or None if it may run on several (or has ended)."""
    try:
        allowed = os.sched_getaffinity(pid)
    except OSError:
        return None
    return next(iter(allowed)) if len(allowed) == 1 else None


def _held(batches: list, cores: list) -> list:
    """The cores the live workers of ``batches`` are pinned to, in the order the batches started
    (a job without workers holds every core)."""
    held = [c for batch in batches for pid, core in batch.workers.items() if _alive(pid)
            for c in (cores if core == ALL_CORES else [core])]
    return list(dict.fromkeys(held))


def _children(pid: int, runs: Optional[str] = WORKER_MODULE) -> list:
    """The live child processes of ``pid`` whose command line names ``runs`` (None: any),
    oldest first. train.py starts other short-lived children too (git for provenance, and a
    Python probe of glfw's library when mujoco is imported)."""
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            fields = _stat(int(entry))
            if fields and int(fields[1]) == pid and fields[0] != "Z" and (runs is None or runs in _cmdline(int(entry))):
                found.append((int(fields[19]), int(entry)))  # start time in clock ticks, pid
    return [child for _, child in sorted(found)]


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").replace("\0", " ")
    except OSError:
        return ""


def _stat(pid: int) -> Optional[list]:
    """``/proc/<pid>/stat`` from its state field on (state, ppid, ...), or None once it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text[text.rindex(")") + 2:].split()  # the command name may hold spaces and parentheses


def _alive(pid: int) -> bool:
    fields = _stat(pid)
    return fields is not None and fields[0] != "Z"


def _wait_for_workers(proc: subprocess.Popen, seconds: float, settle_seconds: float = 1.0) -> list:
    """The worker processes ``proc`` starts (empty if it ends, or starts none within ``seconds``)."""
    deadline = time.monotonic() + seconds
    while proc.poll() is None and time.monotonic() < deadline:
        if _children(proc.pid):
            time.sleep(settle_seconds)  # train.py starts its workers one right after another
            return _children(proc.pid)
        time.sleep(0.1)
    return []


def _place(pid: int, core: int, idle: bool) -> None:
    """Pins every thread of ``pid`` to ``core``, at SCHED_IDLE if ``idle``, else at SCHED_OTHER."""
    try:
        threads = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return  # ended
    policy = os.SCHED_IDLE if idle else os.SCHED_OTHER
    for tid in threads:
        try:
            if os.sched_getaffinity(tid) != {core}:
                os.sched_setaffinity(tid, {core})
            if os.sched_getscheduler(tid) != policy:
                os.sched_setscheduler(tid, policy, os.sched_param(0))  # keeps the thread's nice value
        except ProcessLookupError:
            pass  # the thread ended meanwhile
