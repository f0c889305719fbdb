"""Runs read back from their directories, grouped into settings, and the per-run numbers
that the report's tables and figures are made of.

A run is a directory with config.json and metrics.csv (one row per evaluation).
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import NamedTuple, Optional

import numpy as np

from stac_brax import config as config_lib
from stac_brax import run_io
from stac_brax.config import ConfigError

# Config fields that never make two runs different settings (workers: how a batch's runs were spread over processes).
_NOT_SETTINGS = config_lib.not_settings()


class Run(NamedTuple):
    path: Path
    config: dict
    rows: list  # metrics.csv rows (floats)


def find_runs(paths) -> list:
    """Every run directory at or directly below each path (batches expand into their runs)."""
    runs = []
    for path in map(Path, paths):
        if not path.is_dir():
            raise ConfigError(f"{path} is not a directory")
        candidates = [path] if (path / "metrics.csv").is_file() else sorted(
            p for p in path.iterdir() if (p / "metrics.csv").is_file() and (p / "config.json").is_file())
        if not candidates:
            raise ConfigError(f"{path} holds no run directory (no metrics.csv in it or its subdirectories)")
        for run_dir in candidates:
            rows = run_io.read_metrics_csv(run_dir / "metrics.csv")
            if not rows:  # a run that diverged before its first evaluation
                continue
            runs.append(Run(run_dir, run_io.load_config(run_dir).to_dict(), rows))
    return runs


def _setting_label(config: dict, varying: list) -> str:
    parts = [config["algo"].upper()]
    parts += [f"{name}={config[name]:g}" if isinstance(config[name], float) else f"{name}={config[name]}"
              for name in varying]
    return " ".join(parts)


def group_runs(runs: list) -> dict:
    """{env: {setting label: [Run, ...]}}, settings labelled by the fields that vary."""
    by_env_algo = defaultdict(list)
    for run in runs:
        by_env_algo[(run.config["env"], run.config["algo"])].append(run)
    cells = defaultdict(dict)
    for (env, _), group in sorted(by_env_algo.items()):
        names = sorted(set().union(*[r.config for r in group]) - _NOT_SETTINGS)
        varying = [n for n in names if len({repr(r.config.get(n)) for r in group}) > 1]
        for run in group:
            cells[env].setdefault(_setting_label(run.config, varying), []).append(run)
    return dict(cells)


class Figure(NamedTuple):
    """One table cell: mean and std over n seeds (std None where the paper gives a mean only)."""

    mean: float
    std: Optional[float]
    n: int
    from_paper: bool = False


def mean_std(values) -> Figure:
    """``values`` (one per seed) as a :class:`Figure`: mean and std over them (numpy's, ddof 0)."""
    values = np.asarray(values, dtype=float)
    return Figure(float(np.mean(values)), float(np.std(values)), len(values))


def at_budget(run) -> bool:
    """Whether a run's last evaluation is at its budget (``total_steps``); a run still training, or
    stopped short of it, is not."""
    return run.rows[-1]["env_steps"] >= run.config["total_steps"]


def _summary(directory: Path) -> dict:
    try:
        return json.loads((directory / "summary.json").read_text())
    except (OSError, ValueError):
        return {}


def diverged(run) -> Optional[str]:
    """What stopped a run that diverged (its summary.json's message, or its batch's list of the
    runs that did); None for a run that did not."""
    message = _summary(run.path).get("diverged")
    if isinstance(message, str):  # a batch's own summary holds a list of labels instead
        return message
    return "diverged" if run.path.name in (_summary(run.path.parent).get("diverged") or []) else None


def split_by_budget(runs: list, unfinished: bool = False) -> tuple:
    """``(kept, diverged, short)``: the runs at their budget (:func:`at_budget`), those that
    :func:`diverged`, and the others short of their budget (still training, or stopped). A
    diverged run's last evaluation is the one before its numbers broke, so it is never kept;
    ``unfinished`` keeps the short ones, their last evaluation standing as the final one."""
    broken, whole = [], []
    for run in runs:  # diverged() reads summary files: once per run
        (whole if diverged(run) is None else broken).append(run)
    short = [run for run in whole if not at_budget(run)]
    return [run for run in whole if unfinished or at_budget(run)], broken, short


def final_return(run) -> float:
    """A run's last evaluation return (Table 1's figure)."""
    return run.rows[-1]["eval_return"]


def run_average(run) -> float:
    """A run's evaluation returns averaged over the run (Table 2's figure)."""
    return float(np.mean([row["eval_return"] for row in run.rows]))


def second_half_mean(run, column: str) -> Optional[float]:
    """A run's ``column`` of metrics.csv averaged over its evaluations past half of its budget
    (``total_steps``); None while it has none there."""
    half = run.config["total_steps"] / 2
    late = [row[column] for row in run.rows if row["env_steps"] > half]
    return float(np.mean(late)) if late else None


def beta_column(runs: list) -> Optional[str]:
    """The metrics.csv column that traces a setting's beta: ``beta_expected`` for --beta bandit
    (its beta jumps between arms; the beta its arm probabilities expect is the trend), ``beta``
    for --beta auto and TOP-SAC, None where its runs do not all log one."""
    for column in ("beta_expected", "beta"):
        if all(run.rows and column in run.rows[0] for run in runs):
            return column
    return None


def curves(runs: list, metric: str) -> tuple:
    """(steps, mean, std) of ``metric`` over the runs, on the eval points all runs share."""
    shared = sorted(set.intersection(*[{r["env_steps"] for r in run.rows} for run in runs]))
    values = np.array([[{r["env_steps"]: r[metric] for r in run.rows}[s] for s in shared] for run in runs])
    return np.asarray(shared), values.mean(axis=0), values.std(axis=0)
