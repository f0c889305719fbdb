"""The report's figures: return, value-error and beta curves per task, the summary over the
paper's tasks (``--paper``) and the computation-efficiency figure (``--cost``), with the cost
file it reads. Every figure is written as a PNG.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Optional

import numpy as np

from stac_brax import paper_results, run_io
from stac_brax.config import ConfigError
from stac_brax.run_stats import (curves, final_return, find_runs, group_runs, mean_std, run_average,
                                 split_by_budget)


def plot_cells(by_setting: dict, metric, path: Path, title: str, ylabel: str) -> None:
    """One line per setting: the mean over its seeds with a shaded +-std band.

    ``metric``: the metrics.csv column, or a dict of one per setting label."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.5, 4.2))
    ax = fig.subplots()
    for label, runs in sorted(by_setting.items()):
        steps, mean, std = curves(runs, metric[label] if isinstance(metric, dict) else metric)
        line, = ax.plot(steps, mean, label=f"{label} (n={len(runs)})")
        ax.fill_between(steps, mean - std, mean + std, alpha=0.2, color=line.get_color())
    if metric == "value_error":
        ax.axhline(0.0, color="black", linewidth=0.8)
    ax.set_xlabel("transitions")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    run_io.atomic_write_bytes(path, buf.getvalue())


def plot_batch(batch_dir: Path, path: Path) -> None:
    """The return curves of one ``--seeds``/``--sweep`` batch directory (one figure), without its
    runs that diverged (their rows end early, and would cut every curve at that point)."""
    cells = group_runs(split_by_budget(find_runs([batch_dir]), unfinished=True)[0])
    for env, by_setting in cells.items():
        plot_cells(by_setting, "eval_return", path, f"{env}: eval return", "episode return")


def _paper_means(table: dict, env: str) -> dict:
    """The paper's row of ``table`` for ``env``'s task: {column: mean} ({} for a task it lacks)."""
    row = table.get(paper_results.task_id(env) or "", {})
    return {column: value[0] if isinstance(value, tuple) else value for column, value in row.items()}


def summary_panels(cells: dict) -> list:
    """The summary figure's panels: ``(title, value of a run, [(env, the paper's means)])``, one for
    the final return (Table 1) and one for the run average (Table 2), each with the tasks whose
    paper table has a STAC figure; a panel without such a task is left out."""
    panels = []
    for title, table, value_of in (("final return", paper_results.FINAL_RETURN, final_return),
                                   ("run average", paper_results.AVERAGE_RETURN, run_average)):
        rows = {env: _paper_means(table, env) for env in sorted(cells)}
        tasks = [(env, row) for env, row in rows.items() if "STAC" in row]
        if tasks:
            panels.append((title, value_of, tasks))
    return panels


def plot_summary(cells: dict, path: Path) -> list:
    """All tasks in one figure, two panels: each algorithm's final return (mean +- std over seeds)
    divided by the paper's STAC final return on that task (Table 1), and its run average divided by
    the paper's STAC run average (Table 2), with the paper's own figures (hollow) beside.

    A panel leaves out the tasks whose paper table has no STAC figure (Table 1's BipedalWalker-v3
    row does not read whole, so that task is in the run-average panel only). Returns the legend's
    labels, one per series drawn (empty, and no file, when there is nothing to draw).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = summary_panels(cells)
    if not panels:
        return []
    columns = sorted({paper_results.paper_column(runs[0].config) for _, _, tasks in panels for env, _ in tasks
                      for runs in cells[env].values()} - {None})
    most = max(len(tasks) for _, _, tasks in panels)
    fig, axes = plt.subplots(len(panels), 1, figsize=(1.6 + 1.4 * most, 3.3 * len(panels)), squeeze=False)
    width = 0.8 / max(1, len(columns))
    labels = []

    def label(name):  # a series is labelled at its first point, which need not be on the first task
        if name in labels:
            return None
        labels.append(name)
        return name

    for ax, (title, value_of, tasks) in zip(axes[:, 0], panels):
        for j, column in enumerate(columns):
            color = f"C{j}"
            for i, (env, row) in enumerate(tasks):
                scale = abs(row["STAC"])
                x = i - 0.4 + width * (j + 0.5)
                ours = [runs for runs in cells[env].values() if paper_results.paper_column(runs[0].config) == column]
                if ours:
                    values = [value_of(r) for r in ours[0]]
                    ax.errorbar(x, np.mean(values) / scale, yerr=np.std(values) / scale, fmt="o", color=color,
                                label=label(column), capsize=3)
                if column in row:
                    ax.plot(x + width / 4, row[column] / scale, "o", mfc="none", color=color,
                            label=label(f"{column} (paper)"))
        ax.axhline(1.0, color="grey", lw=0.8, ls=":")
        ax.set_xticks(range(len(tasks)), [f"{env}\n({paper_results.task_id(env)})" for env, _ in tasks], fontsize=8)
        ax.set_xlim(-0.6, most - 0.4)
        ax.set_ylabel(f"{title} / paper's STAC")
        ax.set_title(f"{title.capitalize()} / the paper's STAC {title}", fontsize=9)
    axes[0, 0].set_title(f"{axes[0, 0].get_title()}\nfilled: these runs (mean +- std); hollow: the paper", fontsize=9)
    handles = [h for ax in axes[:, 0] for h in ax.get_legend_handles_labels()[0]]
    axes[0, 0].legend(handles, [h.get_label() for h in handles], fontsize=7, ncol=2)  # every panel's series
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return labels


def read_costs(path: Path) -> dict:
    """{(env, paper column): ms per update} from a CSV with columns ``column`` and ``ms / update``,
    and optionally ``env`` (``benchmarks/compute_table.py --csv`` writes one row per env and
    column); a row without an env (None) stands for every env."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        return {(row.get("env") or None, row["column"]): float(row["ms / update"]) for row in rows}
    except (OSError, KeyError, ValueError) as err:
        raise ConfigError(f"--cost {path}: not a cost table with columns 'column' and 'ms / update' "
                          f"({type(err).__name__}: {err})") from None


def cost_of(costs: dict, env: str, column: str) -> Optional[float]:
    """``column``'s ms per update on ``env`` from :func:`read_costs`: its own row, else a row for every env."""
    return costs.get((env, column), costs.get((None, column)))


def efficiency_points(cells: dict, costs: dict) -> list:
    """``[(env, [(column, ms of updates per transition, mean, std, seeds)])]``, one entry per task
    with a point: each algorithm's final return (mean and std over seeds) and its cost, ms per
    update (:func:`cost_of`) times the runs' UTD ratio (DroQ at G = 5 pays five updates per
    transition). Algorithms without a cost on that task, or without a paper column, are left out."""
    panels = []
    for env in sorted(cells):
        points = []
        for runs in cells[env].values():
            column = paper_results.paper_column(runs[0].config)
            cost = cost_of(costs, env, column) if column else None
            if cost is not None:
                final = mean_std([final_return(r) for r in runs])
                points.append((column, cost * runs[0].config["utd"], final.mean, final.std, final.n))
        if points:
            panels.append((env, sorted(points)))
    return panels


def plot_efficiency(cells: dict, costs: dict, path: Path) -> list:
    """The paper's computation-efficiency claim, one panel per task of :func:`efficiency_points`:
    final return against the measured ms of updates per transition (log scale).

    ``costs``: :func:`read_costs`. Returns the panels' tasks (empty, and no file, when there is
    nothing to draw).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = efficiency_points(cells, costs)
    if not panels:
        return []
    from matplotlib.ticker import NullFormatter

    # One colour per algorithm and one cost axis for every panel, so that panels compare.
    color = {column: f"C{j}" for j, column in enumerate(sorted({p[0] for _, points in panels for p in points}))}
    costs_drawn = [p[1] for _, points in panels for p in points]
    low, high = min(costs_drawn) / 1.3, max(costs_drawn) * 1.3
    ticks = [t for t in (1, 2, 3, 4, 5, 6, 8, 10, 15, 20, 30, 40, 60, 80, 100, 150, 200, 300, 500)
             if low <= t <= high] or [round(low, 1)]
    ticks = ticks[::2] if len(ticks) > 7 else ticks
    fig, axes = plt.subplots(1, len(panels), figsize=(3.4 * len(panels), 3.4), squeeze=False)
    for ax, (env, points) in zip(axes[0], panels):
        for column, cost, mean, std, n in points:
            ax.errorbar(cost, mean, yerr=std, fmt="o", color=color[column], capsize=3, label=f"{column} (n={n})")
        ax.set_xscale("log")
        ax.set_xlim(low, high)
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("ms of updates per transition (measured)")
        ax.set_title(env, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("final return (mean +- std over seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return [env for env, _ in panels]
