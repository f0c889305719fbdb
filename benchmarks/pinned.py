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
from typing import Optional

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


def launch_all(jobs: list, cores: list, nice: int, poll_seconds: float = 5.0) -> dict:
    """Runs ``(command, log path)`` jobs, one per entry of ``cores`` at a time, each pinned to it.

    ``cores``: core ids, or core lists as ``taskset -c`` takes them (``"0,1"``) for a job that
    spreads over several cores.

    Output of each job is appended to its log. Returns ``{log path: exit code}``; a failed job
    is reported on one line and the queue goes on.
    """
    jobs, free, running, codes = list(jobs), list(cores), {}, {}
    env = dict(os.environ, XLA_FLAGS=SINGLE_THREAD)
    while jobs or running:
        while jobs and free:
            core = free.pop(0)
            command, log = jobs.pop(0)
            print(f"core {core}: {' '.join(str(c) for c in command[1:])}", flush=True)
            Path(log).parent.mkdir(parents=True, exist_ok=True)
            with open(log, "a") as out:
                proc = subprocess.Popen(["taskset", "-c", str(core), "nice", "-n", str(nice), *map(str, command)],
                                        stdout=out, stderr=subprocess.STDOUT, env=env)
            running[core] = (proc, log)
        time.sleep(poll_seconds)
        for core, (proc, log) in list(running.items()):
            if proc.poll() is not None:
                if proc.returncode != 0:
                    print(f"core {core}: exit {proc.returncode}; see {log}", flush=True)
                codes[str(log)] = proc.returncode
                del running[core]
                free.append(core)
    return codes


@dataclasses.dataclass
class _Batch:
    pid: int  # the job's process
    workers: dict  # worker pid -> the core it is pinned to (None: every core)
    proc: Optional[subprocess.Popen] = None  # None for a job started elsewhere
    log: Optional[Path] = None

    def ended(self) -> bool:
        return self.proc.poll() is not None if self.proc else not _alive(self.pid)


def launch_overlapped(jobs: list, cores: list, nice: int, running_elsewhere: tuple = (),
                      poll_seconds: float = 5.0, start_seconds: float = 300.0) -> dict:
    """Runs ``(command, log path)`` jobs that each start one worker process per core
    (``train.py --workers len(cores)``), the next job starting as soon as a core is free.

    Five seeds over two workers split 3 + 2, so a batch's second worker ends about a third of
    the batch before its first, and its core would idle. Here the next job starts then: its
    first (largest) workers go to the free cores, its others to busy cores, where they run at
    SCHED_IDLE (only in time the earlier job's worker leaves unused, so the earlier job ends as
    soon as it would alone) until that core's earlier worker ends, and then at ``nice``. At most
    ``len(cores)`` jobs run at once. Every poll re-applies each worker's core and priority to all
    of its threads, so threads XLA starts later follow.

    A job's workers are its child processes, in the order it started them (train.py starts worker
    0, the largest share, first); a job that starts none within ``start_seconds`` holds every
    core until it ends. ``running_elsewhere``: pids of such jobs that another command started
    and that still run here; they count as earlier jobs, each worker holding the core it is
    pinned to. Returns ``{log path: exit code}``; a failed job is reported on one line and the
    queue goes on.
    """
    running = [_Batch(pid, {child: _pinned_core(child) for child in _children(pid)} or {pid: _pinned_core(pid)})
               for pid in running_elsewhere if _alive(pid)]
    jobs, codes = list(jobs), {}
    env = dict(os.environ, XLA_FLAGS=SINGLE_THREAD)
    all_cores = ",".join(map(str, cores))
    while jobs or running:
        busy = _held(running, cores)
        free = [core for core in cores if core not in busy]
        if jobs and free and len(running) < len(cores):
            command, log = jobs.pop(0)
            print(f"cores {all_cores}: {' '.join(str(c) for c in command[1:])}", flush=True)
            Path(log).parent.mkdir(parents=True, exist_ok=True)
            with open(log, "a") as out:
                proc = subprocess.Popen(["taskset", "-c", all_cores, "nice", "-n", str(nice), *map(str, command)],
                                        stdout=out, stderr=subprocess.STDOUT, env=env)
            workers = _wait_for_children(proc, start_seconds, poll_seconds)
            order = free + busy  # busy cores in the order their jobs started
            running.append(_Batch(proc.pid, {pid: order[i % len(order)] for i, pid in enumerate(workers)}
                                  or {proc.pid: None}, proc, Path(log)))
            continue
        for i, batch in enumerate(running):
            earlier = _held(running[:i], cores)
            for pid, core in batch.workers.items():
                if core is not None:
                    _place(pid, core, yielding=core in earlier, nice=nice)
        time.sleep(poll_seconds)
        for batch in [b for b in running if b.ended()]:
            if batch.proc is not None:
                if batch.proc.returncode != 0:
                    print(f"exit {batch.proc.returncode}; see {batch.log}", flush=True)
                codes[str(batch.log)] = batch.proc.returncode
            running.remove(batch)
    return codes


def _pinned_core(pid: int) -> Optional[int]:
    """The one core ``pid`` is pinned to, or None if it may run on several (or has ended)."""
    try:
        allowed = os.sched_getaffinity(pid)
    except OSError:
        return None
    return next(iter(allowed)) if len(allowed) == 1 else None


def _held(batches: list, cores: list) -> list:
    """The cores the live workers of ``batches`` are pinned to, in the order the batches started;
    a batch without workers holds every core."""
    held = [core for batch in batches for pid, core in batch.workers.items() if _alive(pid)
            for core in (cores if core is None else [core])]
    return list(dict.fromkeys(held))


def _children(pid: int) -> list:
    """The live child processes of ``pid`` that run this Python (not, say, a ``git`` it runs),
    oldest first."""
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            fields = _stat(int(entry))
            if fields and int(fields[1]) == pid and fields[0] != "Z" and _runs_python(int(entry)):
                found.append((int(fields[19]), int(entry)))  # start time in clock ticks, pid
    return [child for _, child in sorted(found)]


def _runs_python(pid: int) -> bool:
    try:
        return os.path.realpath(f"/proc/{pid}/exe") == os.path.realpath(sys.executable)
    except OSError:
        return False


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


def _wait_for_children(proc: subprocess.Popen, seconds: float, poll_seconds: float) -> list:
    """The worker processes ``proc`` starts (empty if it ends, or starts none within ``seconds``)."""
    deadline = time.monotonic() + seconds
    while proc.poll() is None and time.monotonic() < deadline:
        children = _children(proc.pid)
        if children:
            time.sleep(min(poll_seconds, 1.0))  # train.py starts its workers one right after another
            return _children(proc.pid)
        time.sleep(min(poll_seconds, 1.0))
    return []


def _place(pid: int, core: int, yielding: bool, nice: int) -> None:
    """Pins every thread of ``pid`` to ``core``, at SCHED_IDLE while ``yielding``, else at ``nice``."""
    try:
        threads = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return  # ended
    for tid in threads:
        try:
            if os.sched_getaffinity(tid) != {core}:
                os.sched_setaffinity(tid, {core})
            policy = os.SCHED_IDLE if yielding else os.SCHED_OTHER
            if os.sched_getscheduler(tid) != policy:
                os.sched_setscheduler(tid, policy, os.sched_param(0))
                if not yielding:
                    os.setpriority(os.PRIO_PROCESS, tid, nice)
        except OSError:
            pass  # the thread ended meanwhile
