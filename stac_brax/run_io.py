"""Run directory I/O: config.json, metrics.csv, checkpoints, learning-curve PNG.

A run directory holds:
  config.json     the resolved Config (every preset filled in)
  metrics.csv     one row per evaluation (columns: METRIC_COLUMNS)
  summary.json    final return, throughput, time split, compile times
  checkpoint.msgpack  the final TrainState (flax serialization)
  learning_curve.png  eval return (+- std over eval episodes) against transitions
Every file is written to a temporary name and renamed, so a crash never
leaves a half-written file behind.
"""

from __future__ import annotations

import csv
import io
import json
import os
import tempfile
import time
from pathlib import Path

import flax.serialization

from stac_brax.config import Config, ConfigError


def default_run_dir(cfg: Config) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{cfg.env}-{cfg.algo}-seed{cfg.seed}-{stamp}"


def check_writable(path: Path) -> None:
    """Raises ConfigError if ``path`` exists or its nearest existing parent is not writable."""
    if path.exists():
        raise ConfigError(f"output directory {path} already exists; choose another --out")
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"output directory {path} cannot be created: {parent} is not writable")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Writes ``data`` to ``path`` via a temporary file in the same directory and a rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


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


def read_metrics_csv(path: Path) -> list[dict]:
    """Rows of a metrics.csv, values as floats."""
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def save_checkpoint(path: Path, state) -> None:
    atomic_write_bytes(path, flax.serialization.to_bytes(state))


def load_checkpoint(path: Path, template):
    """Restores a pytree saved by :func:`save_checkpoint` into the structure of ``template``."""
    return flax.serialization.from_bytes(template, Path(path).read_bytes())


def load_config(run_dir: Path) -> Config:
    return Config.from_dict(json.loads((Path(run_dir) / "config.json").read_text()))


def plot_learning_curve(rows: list[dict], path: Path, title: str) -> None:
    """Eval return with a +-std band (over eval episodes) against transitions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    steps = np.array([r["env_steps"] for r in rows])
    mean = np.array([r["eval_return"] for r in rows])
    std = np.array([r["eval_return_std"] for r in rows])
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(steps, mean, label="eval return")
    ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
    ax.set_xlabel("transitions")
    ax.set_ylabel("episode return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
