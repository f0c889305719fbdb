"""Runs a queue of train.py processes, one pinned to each core at a time, at low priority.

Two single-threaded programs pinned one per core train at nearly twice the rate
of one program over both cores (docs/performance.md), so long batches of
independent runs go through this queue: each job gets the next free core, with
XLA's CPU backend single-threaded and the process (every thread it starts
inherits it) at ``nice``.
"""

from __future__ import annotations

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
