"""Where a run came from: code version, command line, library versions, machine.

Every run directory gets ``provenance.json``: a list of segments, one per
process that trained it (the first run, then each ``--resume``), each with the
git commit of the code and whether the code differed from it, the command
line, the versions of Python and the libraries that decide the numbers, the
CPU and the JAX devices, and the first and last transition it trained.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Optional

FILE = "provenance.json"
LIBRARIES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax", "optax", "gymnasium", "numpy")
# The code whose changes change results; run directories under results/ are not among them.
CODE_PATHS = ("stac_brax", "envs", "train.py", "pyproject.toml")
_REPO = Path(__file__).resolve().parents[1]


def git_state(repo: Path = _REPO) -> dict:
    """``{"commit": sha, "dirty": bool}`` of the checkout holding this code, or a note that there is none."""
    def git(*args):
        return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, timeout=10)

    try:
        head = git("rev-parse", "HEAD")
        if head.returncode != 0:
            return {"commit": "not a git checkout"}
        # Untracked files count too: a new module not yet committed changes what runs.
        status = git("status", "--porcelain", "--", *CODE_PATHS)
        return {"commit": head.stdout.strip(), "dirty": bool(status.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"commit": "not a git checkout (git not available)"}


def _version(name: str) -> Optional[str]:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def collect(first_transition: int) -> dict:
    """One segment's facts about this process (its last transition is filled in later)."""
    import jax

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        **git_state(),
        "command": [Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "python", *sys.argv[1:]],
        "python": platform.python_version(),
        "versions": {name: _version(name) for name in LIBRARIES},
        "cpu": cpu_model(),
        "cores": cores,
        "devices": [str(d) for d in jax.devices()],
        "first_transition": int(first_transition),
        "last_transition": int(first_transition),
    }


def read(run_dir: Path) -> list:
    """The segments recorded in ``run_dir`` (empty when it has none)."""
    path = Path(run_dir) / FILE
    if not path.is_file():
        return []
    return json.loads(path.read_text()).get("segments", [])


def start_segment(run_dir: Path, first_transition: int, resumed: bool = False) -> None:
    """Starts ``run_dir``'s provenance with this process's segment; a resumed run appends one.

    On a resume the previous segment trained at least up to ``first_transition``; a
    ``--workers`` batch stopped part way records that only here, since its parent
    process, which writes this file, never checkpoints.
    """
    from stac_brax import run_io

    segments = read(run_dir) if resumed else []
    if segments and segments[-1].get("last_transition", 0) < first_transition:
        segments[-1]["last_transition"] = int(first_transition)
    run_io.write_json(Path(run_dir) / FILE, {"segments": segments + [collect(first_transition)]})


def end_segment(run_dir: Path, last_transition: int) -> None:
    """Records how far the latest segment trained."""
    from stac_brax import run_io

    segments = read(run_dir)
    if segments:
        segments[-1]["last_transition"] = int(last_transition)
        run_io.write_json(Path(run_dir) / FILE, {"segments": segments})


def describe(segments: list) -> str:
    """One line per segment: transitions, commit (and dirty), the main versions, the CPU."""
    lines = []
    for s in segments:
        commit = s.get("commit", "?")
        commit = commit[:12] + (" (code modified)" if s.get("dirty") else "") if len(commit) == 40 else commit
        v = s.get("versions", {})
        lines.append(f"transitions {s['first_transition']}-{s['last_transition']}: commit {commit}; "
                     f"jax {v.get('jax')}, mujoco {v.get('mujoco')}, mujoco-mjx {v.get('mujoco-mjx')}, "
                     f"brax {v.get('brax')}; {s.get('cpu')} x{s.get('cores')}")
    return "\n".join(lines)
