"""Wall-clock time to a fixed return: many envs with few updates per transition against UTD 1.

    python benchmarks/utd_wallclock.py --env hopper --target 1000 --seeds 3 --updates 100000
    python benchmarks/utd_wallclock.py --env hopper --target 1000 --report     # table and plot only

Every config runs the same number of gradient updates per vector step
(``num_envs * utd``), so they differ only in how many transitions each update
budget collects (default: 16 envs at UTD 1, 64 at 1/4, 256 at 1/16 — 16 updates
per vector step each). Each run gets the same total number of updates
(``--updates``) after the same ``--start_steps`` random transitions, hence
``start_steps + updates / utd`` transitions, and the same number of
evaluations; batch size, networks and learning rates are the defaults (Table 4:
batch 256, 256-256, critic 1e-3, actor and alpha 3e-4). The replay buffer holds
every transition up to 1M, so the many-env configs also keep more data; their
warm-up, a fixed number of transitions, takes fewer vector steps.

Runs are ``train.py`` processes, one pinned to each core (XLA single-threaded,
at ``--nice``), two at a time on a 2-core machine; finished runs are skipped and
interrupted ones resumed, so the command can be rerun until done. Time to the
target is the training wall-clock (``train_seconds`` of metrics.csv: no
compilation, no evaluation) at the first evaluation whose mean return reaches
``--target``. Printed: one Markdown row per config (runs reaching the target,
mean +- std of seconds and transitions to it, final return); written:
``<out>/<env>/utd_wallclock.png`` (return against training seconds).
"""

from __future__ import annotations

import os
import sys

# Run as a script, Python puts benchmarks/ first on sys.path, where benchmarks/envs.py
# would shadow the envs package: look up imports from the repository root instead.
sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

import argparse
from fractions import Fraction
from pathlib import Path

import numpy as np

from benchmarks.pinned import launch_all, trainer_import_error, usable_cores
from stac_brax import run_io, run_state

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ((16, Fraction(1)), (64, Fraction(1, 4)), (256, Fraction(1, 16)))


def config_name(num_envs: int, utd: Fraction) -> str:
    return f"envs{num_envs}-utd{utd.numerator}_{utd.denominator}"


def run_command(env: str, num_envs: int, utd: Fraction, seed: int, updates: int, evals: int, run_dir: Path,
                start_steps: int = 10_000) -> list:
    """The train.py command line of one run (or its resume, if it left a checkpoint)."""
    if run_state.existing_resume_path(run_dir / run_io.RESUME_FILE):
        return [sys.executable, str(ROOT / "train.py"), "--resume", str(run_dir), "--no_progress"]
    total = start_steps + int(updates / utd)
    return [sys.executable, str(ROOT / "train.py"), "--env", env, "--num_envs", str(num_envs),
            "--utd", str(float(utd)), "--seed", str(seed), "--total_steps", str(total),
            "--start_steps", str(start_steps),
            "--buffer_size", str(min(total, 1_000_000)), "--eval_every", str(total // evals),
            "--out", str(run_dir), "--overwrite", "--no_progress"]


def time_to_return(rows: list, target: float):
    """(training seconds, transitions) at the first evaluation reaching ``target``; None if none does."""
    for row in rows:
        if row["eval_return"] >= target:
            return row["train_seconds"], row["env_steps"]
    return None


def summarize(runs: dict, target: float) -> list:
    """One table row per config from ``{config: [rows of each seed]}``."""
    table = []
    for name, seeds in runs.items():
        reached = [t for t in (time_to_return(rows, target) for rows in seeds) if t is not None]
        seconds, steps = np.array([t[0] for t in reached]), np.array([t[1] for t in reached])
        finals = [rows[-1]["eval_return"] for rows in seeds if rows]
        table.append({
            "config": name,
            "reached": f"{len(reached)}/{len(seeds)}",
            "seconds": f"{seconds.mean():.0f} +- {seconds.std():.0f}" if reached else "-",
            "transitions": f"{steps.mean():.0f} +- {steps.std():.0f}" if reached else "-",
            "final return": f"{np.mean(finals):.1f} +- {np.std(finals):.1f}" if finals else "-",
        })
    return table


def markdown(table: list) -> str:
    columns = list(table[0])
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(str(row[c]) for c in columns) + " |" for row in table]
    return "\n".join(lines)


def plot(runs: dict, target: float, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for i, (name, seeds) in enumerate(runs.items()):
        for k, rows in enumerate(seeds):
            ax.plot([r["train_seconds"] for r in rows], [r["eval_return"] for r in rows], color=f"C{i}",
                    alpha=0.8, label=name if k == 0 else None)
    ax.axhline(target, color="k", ls=":", lw=1, label=f"target {target:g}")
    ax.set(xlabel="training wall-clock (s, one core)", ylabel="eval return", title=title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="hopper")
    p.add_argument("--target", type=float, required=True, help="the eval return to reach")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--updates", type=int, default=100_000, help="gradient updates per run")
    p.add_argument("--evals", type=int, default=20, help="evaluations per run")
    p.add_argument("--start_steps", type=int, default=10_000, help="random transitions before the updates")
    p.add_argument("--cores", type=int, default=len(usable_cores()))
    p.add_argument("--nice", type=int, default=19)
    p.add_argument("--out", default=str(ROOT / "results" / "utd"))
    p.add_argument("--report", action="store_true", help="only the table and plot of the runs that exist")
    args = p.parse_args()
    env_dir = Path(args.out) / args.env
    dirs = {config_name(n, u): [env_dir / config_name(n, u) / f"seed{s}" for s in range(args.seeds)]
            for n, u in CONFIGS}
    if not args.report:
        jobs = []
        for (n, u), (name, seed_dirs) in zip(CONFIGS, dirs.items()):
            for seed, d in enumerate(seed_dirs):
                if (d / "summary.json").exists():
                    continue
                d.parent.mkdir(parents=True, exist_ok=True)
                jobs.append((run_command(args.env, n, u, seed, args.updates, args.evals, d, args.start_steps), d.parent / f"seed{seed}.log"))
        if jobs and (why := trainer_import_error(ROOT)):
            raise SystemExit(why)
        launch_all(jobs, usable_cores()[:args.cores], args.nice)
    runs = {name: [run_io.read_metrics_csv(d / "metrics.csv") for d in seed_dirs if (d / "metrics.csv").exists()]
            for name, seed_dirs in dirs.items()}
    runs = {name: seeds for name, seeds in runs.items() if seeds}
    if not runs:
        sys.exit(f"no runs under {env_dir}")
    print(markdown(summarize(runs, args.target)))
    plot(runs, args.target, env_dir / "utd_wallclock.png", f"{args.env}: time to return {args.target:g}")
    print(f"plot: {env_dir / 'utd_wallclock.png'}")


if __name__ == "__main__":
    main()
