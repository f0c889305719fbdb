"""The paper's tasks, STAC, SAC and the baselines, 5 seeds each at the paper's budgets: the batches of results/.

    python benchmarks/paper_tasks.py              # train every batch not yet done, one per core
    python benchmarks/paper_tasks.py --status     # each batch's progress and seed-hours left, as a Markdown table
    python benchmarks/paper_tasks.py --only walker2d halfcheetah
    python benchmarks/paper_tasks.py --study beta  # --beta auto and beta 0 beside Table 5's beta
    python benchmarks/paper_tasks.py --study bandit  # --beta bandit beside them
    python benchmarks/paper_tasks.py --study baselines  # TQC, TOP-SAC, DroQ on walker2d and hopper
    python benchmarks/paper_tasks.py --study campaign baselines beta_auto  # the whole queue
    python benchmarks/paper_tasks.py --study beta campaign --workers 2  # one queue, in this order
    python benchmarks/paper_tasks.py --per_seed --only humanoid ant  # each seed its own process
    python benchmarks/paper_tasks.py --per_seed --jobs 3 --only humanoid  # three seeds over both cores

Each batch is one ``train.py --seeds 5`` process (its seeds vmapped in one
program) writing ``results/runs/<task>-<algo>-<budget>``, Table 5's preset,
16 envs, UTD 1, an evaluation every ``eval_every`` transitions. Batches go
through a queue, one pinned to each core, XLA single-threaded, at ``--nice``
(benchmarks/pinned.py); by default a batch runs on a single core.
``--workers 2`` runs each batch over both cores instead (``train.py --workers
2``: seeds 0-2 on one core, 3-4 on the other), which ends a batch in about 60%
of the time: for a batch that must finish before its machine, and the resume
state on it, is gone. The next batch starts as soon as the smaller worker ends,
its larger worker on the freed core and its smaller one on the busy core at
SCHED_IDLE (about a sixth of it) until the earlier batch ends (benchmarks/pinned.py), so no core
idles between batches; batches that another command runs count as earlier ones. A batch
with a ``summary.json`` is done and skipped; one with a resume state continues
with ``--resume``; one that another live process is writing is skipped. Stop the command at any time (its batches
keep their last checkpoint, every ``checkpoint_every`` transitions) and run it
again to continue.

``--per_seed`` trains each seed of a batch that is not done as its own
``train.py --seed k`` process into ``<batch>/seed<k>`` (the program and random
keys the seed has inside the batch), one per core (``--jobs 3``: three at once
on two cores, each pinned to one and moved round them, so that they end
together), each with its own resume
state, and writes the batch's ``config.json``, ``summary.json`` and
``learning_curves.png`` when its last seed ends. A seed then needs a machine
for its own training time only, not the batch's. The next seed is picked when
a core frees, so seeds that another command trains are left to it, and one
such queue per core (``taskset -c 1 python benchmarks/paper_tasks.py
--per_seed``) cooperates with the others. A batch that has seeds trained this
way is never restarted whole (its state is ``seeds``): without ``--per_seed``
it is skipped.

``--study beta`` runs the adaptive-pessimism batches instead: STAC with
``--beta auto`` and with ``--beta 0`` on hopper, halfcheetah and
InvertedDoublePendulum-v4 (``<task>-stac-beta_auto-<budget>k``,
``<task>-stac-beta0-<budget>k``), to set beside the campaign's STAC batch,
which has Table 5's beta. ``--study bandit`` runs STAC with ``--beta bandit``
on the same tasks (``<task>-stac-beta_bandit-<budget>k``). ``--study beta_down``
runs ``--beta auto --beta_auto_down 0.25`` (beta falls at a quarter of the
rate it rises) on them, hopper first (``<task>-stac-beta_auto_down0.25-<budget>k``).
``--study beta_auto`` runs ``--beta auto`` on the paper's other tasks (walker2d,
humanoid, ant and the two Box2D walkers), beside their campaign batches.
``--study baselines`` runs TQC, TOP-SAC and DroQ (G=1: UTD 1, dropout 0.01,
LayerNorm) on walker2d and hopper with their Table 4/5 presets
(``<task>-<algo>-<budget>``). The Box2D walkers (BipedalWalker-v3,
BipedalWalkerHardcore-v3) step Gymnasium's envs through the bridge, with their
own time limits (1600 and 2000 steps).

``--status`` reads each batch's files: its state (from summary.json, lock and resume
files) and, from metrics.csv, the transitions of the least
advanced seed (and of the most advanced, where they differ), the mean +- std over seeds of the last evaluation every seed
has reached and of the evaluations averaged up to it, and the training rate
(transitions per second per seed, from ``train_seconds``), with the seed-hours left at the
most advanced seed's rate, and their total over the batches.
"""

from __future__ import annotations

import os
import sys

# Run as a script, Python puts benchmarks/ first on sys.path, where benchmarks/envs.py
# would shadow the envs package: look up imports from the repository root instead.
sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

import argparse
import dataclasses
import json
import socket
from pathlib import Path
from typing import Optional

import numpy as np

from benchmarks.pinned import launch_all, launch_overlapped, trainer_import_error, usable_cores
# figures, report, sweep and workers are imported here, not where used: the queue runs for days while the
# code may change under it, and a module imported late can fail to match those imported early.
from stac_brax import figures, report, run_io, run_state, sweep, workers  # noqa: F401
from stac_brax.config import ConfigError
from stac_brax.workers import final_returns

ROOT = Path(__file__).resolve().parents[1]
SEEDS = 5
ALGOS = ("stac", "sac")


@dataclasses.dataclass(frozen=True)
class Task:
    """One paper task: the short name of its batches, the ``--env`` it trains on, budget and evaluation spacing."""

    name: str
    env: str
    total_steps: int = 300_000
    eval_every: int = 5_000


# In the campaign's order. humanoid and InvertedDoublePendulum-v4 train through the
# Gymnasium bridge (MuJoCo C, exact v4): for humanoid it steps faster and compiles in
# seconds where the MJX model takes minutes (docs/envs.md).
TASKS = (
    Task("hopper", "hopper"),
    Task("walker2d", "walker2d"),
    Task("halfcheetah", "halfcheetah"),
    Task("humanoid", "gym:Humanoid-v4"),
    Task("ant", "ant"),
    Task("InvertedDoublePendulum-v4", "gym:InvertedDoublePendulum-v4", total_steps=50_000, eval_every=2_500),
    # Box2D has no JAX port: Gymnasium's envs through the bridge, with their own time limits (1600, 2000).
    Task("BipedalWalker-v3", "BipedalWalker-v3"),
    Task("BipedalWalkerHardcore-v3", "BipedalWalkerHardcore-v3"),
)


@dataclasses.dataclass(frozen=True)
class Batch:
    """One ``--seeds 5`` batch: a task, an algorithm, and the flags it adds to the task's preset."""

    task: Task
    algo: str
    flags: tuple = ()
    tag: str = ""  # names the flags in the directory name

    def run_dir(self, out: Path) -> Path:
        """Where the batch lives: ``<out>/<task>-<algo>[-<tag>]-<budget>k``."""
        tag = f"-{self.tag}" if self.tag else ""
        return Path(out) / f"{self.task.name}-{self.algo}{tag}-{self.task.total_steps // 1000}k"

    def command(self, directory: Path, workers: int = 1) -> list:
        """The train.py command of the batch over ``workers`` processes, or its resume if it left a
        resume state (a resume keeps the split the batch started with)."""
        if has_resume_state(directory):
            return [sys.executable, ROOT / "train.py", "--resume", directory, "--no_progress"]
        return [*self._training(), "--seeds", str(SEEDS), *(["--workers", str(workers)] if workers > 1 else []),
                "--out", directory, "--overwrite", "--no_progress"]

    def seed_command(self, directory: Path, seed: int) -> list:
        """The train.py command of one seed of the batch as its own process, into ``<directory>/seed<seed>``,
        or its resume if it left a resume state. The seed trains with the program and the random keys it
        has inside the batch (a ``--workers`` worker with one seed runs the same)."""
        d = seed_dir(directory, seed)
        if run_state.existing_resume_path(d / run_io.RESUME_FILE):
            return [sys.executable, ROOT / "train.py", "--resume", d, "--no_progress"]
        return [*self._training(), "--seed", str(seed), "--out", d, "--overwrite", "--no_progress"]

    def _training(self) -> list:
        task = self.task
        return [sys.executable, ROOT / "train.py", "--env", task.env, "--algo", self.algo, *self.flags,
                "--num_envs", "16", "--total_steps", str(task.total_steps),
                "--buffer_size", str(task.total_steps), "--eval_every", str(task.eval_every)]


CAMPAIGN = tuple(Batch(task, algo) for task in TASKS for algo in ALGOS)
BETA_STUDY_TASKS = ("hopper", "halfcheetah", "InvertedDoublePendulum-v4")
BETA_STUDY = tuple(Batch(task, "stac", flags, tag)
                   for task in TASKS if task.name in BETA_STUDY_TASKS
                   for flags, tag in ((("--beta", "auto"), "beta_auto"), (("--beta", "0"), "beta0")))
# --beta auto on the paper's other tasks, beside their Table 5 batches of the campaign.
BETA_AUTO_TASKS = ("walker2d", "humanoid", "ant", "BipedalWalker-v3", "BipedalWalkerHardcore-v3")
BETA_AUTO_STUDY = tuple(Batch(task, "stac", ("--beta", "auto"), "beta_auto")
                        for name in BETA_AUTO_TASKS for task in TASKS if task.name == name)
# The paper's other columns (Tables 1-2): TQC, TOP-SAC and DroQ at G=1 (its default UTD 1) on two tasks.
BASELINE_TASKS = ("walker2d", "hopper")
# TOP-SAC last: with 16 envs its bandit credits an arm with episodes it shaped only in part (docs/algorithm.md).
BASELINE_ALGOS = ("tqc", "droq", "topsac")
BASELINES = tuple(Batch(task, algo) for algo in BASELINE_ALGOS
                  for name in BASELINE_TASKS for task in TASKS if task.name == name)
BANDIT_STUDY = tuple(Batch(task, "stac", ("--beta", "bandit"), "beta_bandit")
                     for task in TASKS if task.name in BETA_STUDY_TASKS)
# The one change of the rule tried: beta falls at a quarter of the rate it rises (docs/algorithm.md).
BETA_DOWN_STUDY = tuple(Batch(task, "stac", ("--beta", "auto", "--beta_auto_down", "0.25"), "beta_auto_down0.25")
                        for name in ("hopper", "InvertedDoublePendulum-v4", "halfcheetah")
                        for task in TASKS if task.name == name)
STUDIES = {"campaign": CAMPAIGN, "baselines": BASELINES, "beta": BETA_STUDY, "beta_auto": BETA_AUTO_STUDY,
           "bandit": BANDIT_STUDY, "beta_down": BETA_DOWN_STUDY}


def has_resume_state(directory: Path) -> bool:
    """Whether the batch left a resume state: one process's, or its ``--workers`` processes'."""
    return bool(run_state.existing_resume_path(directory / run_io.RESUME_FILE)
                or run_state.has_worker_resume_files(directory))


def state(directory: Path) -> str:
    """``done``, ``running`` (another live process writes it, or one of its seeds), ``resumable``,
    ``seeds`` (a seed finished or resumable on its own: only ``--per_seed`` continues it),
    ``started`` (metrics, no resume state: it restarts) or ``new``."""
    if (directory / "summary.json").exists():
        return "done"
    try:
        run_io.check_not_locked(directory, "")
    except ConfigError:
        return "running"
    if has_resume_state(directory):
        return "resumable"
    seeds = [seed_state(directory, s) for s in range(SEEDS)]
    if "running" in seeds:
        return "running"
    if any(s in ("done", "resumable") for s in seeds):
        return "seeds"  # restarting the batch would delete them: --per_seed trains the rest
    return "started" if any(directory.glob("seed*/metrics.csv")) else "new"


def seed_dir(directory: Path, seed: int) -> Path:
    return Path(directory) / f"seed{seed}"


def seed_state(directory: Path, seed: int, total_steps: Optional[int] = None) -> str:
    """One seed's state inside a batch: ``done`` (its summary.json, at ``total_steps`` when given, or
    saying it diverged: a rerun of the same seed would diverge alike), ``running`` (a live process
    writes it), ``resumable`` (its own resume state) or ``todo``."""
    d = seed_dir(directory, seed)
    if (d / "summary.json").is_file():
        summary = json.loads((d / "summary.json").read_text())
        if total_steps is None or summary.get("env_steps", 0) >= total_steps or "diverged" in summary:
            return "done"
    try:
        run_io.check_not_locked(d, "")
    except ConfigError:
        return "running"
    return "resumable" if run_state.existing_resume_path(d / run_io.RESUME_FILE) else "todo"


def per_seed_jobs(batch: Batch, out: Path, logs: Path) -> list:
    """``(command, log path)`` for each seed of ``batch`` still to train as its own process
    (none for a batch that is done, or that one process or a batch-wide resume state holds; seeds that
    other processes train are left to them)."""
    d = batch.run_dir(out)
    try:
        run_io.check_not_locked(d, "")
    except ConfigError:
        return []
    if (d / "summary.json").exists() or has_resume_state(d):
        return []
    return [(batch.seed_command(d, s), Path(logs) / f"{d.name}-seed{s}.log") for s in range(SEEDS)
            if seed_state(d, s, batch.task.total_steps) in ("todo", "resumable")]


def finish(batch: Batch, out: Path) -> Optional[dict]:
    """Writes the batch's config.json, summary.json and learning_curves.png once every seed is done
    (each trained in its own process); returns the summary, or None while a seed is not done."""
    d = batch.run_dir(out)
    if (d / "summary.json").exists() or any(seed_state(d, s, batch.task.total_steps) != "done"
                                            for s in range(SEEDS)):
        return None
    # The batch's config is its seeds' with the seed range in place of one seed, as --seeds 5 writes it,
    # and one process per seed.
    cfg = dataclasses.replace(run_io.load_config(seed_dir(d, 0)), seed=0, seeds=SEEDS, out=str(d), workers=str(SEEDS))
    run_io.write_json(d / "config.json", cfg.to_dict())
    return workers.write_batch_summary(cfg, d, sweep.runs(cfg), concurrent=False)


def progress(directory: Path) -> Optional[dict]:
    """A batch's progress from its seeds' metrics.csv, or None before its first evaluation row.

    Keys: ``seeds`` (with rows), ``transitions`` (of the least advanced seed), ``most`` (of
    the most advanced one: a ``--workers`` batch's workers go at their own pace), ``last`` and
    ``average`` (mean, std over seeds of the last common evaluation and of the evaluations
    averaged up to it), ``rate`` (mean transitions per training second per seed), ``trained``
    (transitions summed over the seeds), ``lead_rate`` (the most advanced seed's rate: the one
    least inflated by the fast random-action start).
    """
    runs = [run_io.read_metrics_csv(p) for p in sorted(directory.glob("seed*/metrics.csv"))]
    runs = [rows for rows in runs if rows]
    if not runs:
        return None
    steps = min(rows[-1]["env_steps"] for rows in runs)
    upto = [[r for r in rows if r["env_steps"] <= steps] for rows in runs]
    last = [rows[-1]["eval_return"] for rows in upto]
    average = [np.mean([r["eval_return"] for r in rows]) for rows in upto]
    rate = [rows[-1]["env_steps"] / rows[-1]["train_seconds"] for rows in runs if rows[-1]["train_seconds"] > 0]
    return {"seeds": len(runs), "transitions": int(steps),
            "most": int(max(rows[-1]["env_steps"] for rows in runs)), "last": (float(np.mean(last)), float(np.std(last))),
            "average": (float(np.mean(average)), float(np.std(average))),
            "rate": float(np.mean(rate)) if rate else float("nan"),
            "trained": int(sum(rows[-1]["env_steps"] for rows in runs)),
            "lead_rate": max(((rows[-1]["env_steps"], rows[-1]["env_steps"] / rows[-1]["train_seconds"])
                              for rows in runs if rows[-1]["train_seconds"] > 0), default=(0, float("nan")))[1]}


def writers_here(out: Path) -> list:
    """Pids of the live processes on this machine that write a run directory under ``out``."""
    owners = [run_io.lock_owner(lock.parent) for lock in sorted(Path(out).glob(f"*/{run_io.LOCK_FILE}"))]
    return [pid for pid, host in filter(None, owners) if host == socket.gethostname() and run_io.alive(pid)]


def status_table(batches, out: Path) -> str:
    """One Markdown row per batch: state, transitions per seed, returns so far, rate, and the
    seed-hours left at its most advanced seed's rate (a seed on one core; the seeds a batch has
    not begun at that rate too), then a line with the total over the batches that have a rate."""
    lines = ["| batch | state | seeds | transitions per seed | last eval return | average so far | "
             "transitions/s per seed | seed-hours left |", "|---|---|---|---|---|---|---|---|"]
    hours_left, without_rate = 0.0, []
    for batch in batches:
        d, budget = batch.run_dir(out), batch.task.total_steps
        p = progress(d)
        now = state(d)
        done = now == "done"
        if p is None:
            lines.append(f"| {d.name} | {now} | 0 | 0 of {budget:,} | - | - | - | {'0' if done else '-'} |")
            without_rate += [] if done else [d.name]
            continue
        hours = 0.0 if done else max(0, SEEDS * budget - p["trained"]) / p["lead_rate"] / 3600
        if np.isfinite(hours):
            hours_left += hours
        ahead = f" (up to {p['most']:,})" if p["most"] > p["transitions"] else ""
        lines.append(f"| {d.name} | {now} | {p['seeds']} | {p['transitions']:,}{ahead} of {budget:,} | "
                     f"{p['last'][0]:.1f} +- {p['last'][1]:.1f} | {p['average'][0]:.1f} +- {p['average'][1]:.1f} | "
                     f"{p['rate']:.1f} | {hours:.1f} |")
    lines.append("")
    lines.append(f"Seed-hours left in the batches with a rate: {hours_left:.1f} (one seed per core, at each "
                 "batch's most advanced seed's rate, which includes its fast random-action start)" + (
                     f"; not begun, so no rate yet: {len(without_rate)} batches ({', '.join(without_rate)})"
                     if without_rate else ""))
    return "\n".join(lines)


def per_seed(batches: list, out: Path, logs: Path, cores: list, nice: int, poll_seconds: float = 5.0,
             at_once: Optional[int] = None) -> int:
    """The ``--per_seed`` queue: every seed left of ``batches``, one process per core, or ``at_once``
    processes over the cores (:func:`launch_all`); each batch is finished as its last seed ends.
    Returns the exit code: 1 if a seed's process failed.

    The next seed is chosen when a core frees, from the files as they are then, so seeds that
    another command (another queue, or train.py by hand) trains meanwhile are left to it, and
    one queue per core may run side by side. A seed whose process failed is not retried.
    """
    owner = {}  # log path -> batch, of the seeds this queue started

    def next_seed():
        for batch in batches:
            for command, log in per_seed_jobs(batch, out, logs):
                if str(log) not in owner:
                    owner[str(log)] = batch
                    return command, log
        return None

    def seeds():
        while (job := next_seed()) is not None:
            yield job

    if any(per_seed_jobs(batch, out, logs) for batch in batches) and (why := trainer_import_error(ROOT)):
        raise SystemExit(why)

    def finish_batch(batch: Batch) -> None:
        summary = finish(batch, out)
        if summary is not None:
            mean, std = final_returns(summary)
            print(f"{batch.run_dir(out).name}: done, final eval return {mean:.1f} +- {std:.1f}", flush=True)

    def on_exit(log: Path, code: int) -> None:
        if code == 0:
            finish_batch(owner[str(log)])

    for batch in batches:
        finish_batch(batch)  # its seeds may all have ended before this queue
    codes = launch_all(seeds(), cores, nice, poll_seconds, on_exit=on_exit, at_once=at_once)
    for batch in batches:
        finish_batch(batch)  # a seed another command trained may have ended last
    print(status_table(batches, out))
    return 1 if any(codes.values()) else 0


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", nargs="+", metavar="TASK", choices=[t.name for t in TASKS],
                   help="these tasks only (default: all, in the campaign's order)")
    p.add_argument("--algos", nargs="+", choices=ALGOS + BASELINE_ALGOS, default=list(ALGOS + BASELINE_ALGOS))
    p.add_argument("--study", nargs="+", choices=list(STUDIES), default=["campaign"],
                   help="which batches: the paper's STAC and SAC (campaign), TQC, TOP-SAC and DroQ on walker2d and "
                        "hopper (baselines), the adaptive-beta study (beta) and its other tasks (beta_auto), "
                        "its bandit rule (bandit), the auto rule with --beta_auto_down 0.25 (beta_down); several "
                        "go into one queue in the order given")
    p.add_argument("--cores", type=int, default=len(usable_cores()),
                   help="cores to use: one batch per core, or per --workers cores")
    p.add_argument("--workers", type=int, default=1,
                   help="worker processes per new batch, each pinned to its own core (train.py --workers); "
                        "a batch then ends sooner; with one worker per core the next batch starts on the "
                        "first core a batch frees")
    p.add_argument("--per_seed", action="store_true",
                   help="train each seed not yet done as its own train.py --seed process into <batch>/seed<k>, "
                        "one per core, each with its own resume state; a batch's summary is written when its "
                        "last seed ends (for batches longer than a machine keeps their resume state)")
    p.add_argument("--jobs", type=int, default=None,
                   help="with --per_seed: this many seed processes at once (default: one per core); with "
                        "more jobs than cores each is pinned to one core (so that it computes as on one core), "
                        "and they move round the cores every 20 s, so that they end together (3 humanoid "
                        "seeds on 2 cores: each at 2/3 of a core)")
    p.add_argument("--nice", type=int, default=19)
    p.add_argument("--out", default=str(ROOT / "results" / "runs"))
    p.add_argument("--logs", default=str(ROOT / "logs"), help="each batch's output goes to <logs>/<batch>.log")
    p.add_argument("--status", action="store_true", help="print each batch's progress and exit")
    args = p.parse_args()
    batches = [b for study in dict.fromkeys(args.study) for b in STUDIES[study]
               if (args.only is None or b.task.name in args.only) and b.algo in args.algos]
    out = Path(args.out)
    cores = usable_cores()[:args.cores]
    if not 1 <= args.workers <= len(cores):
        raise SystemExit(f"--workers must be between 1 and the {len(cores)} cores to use, got {args.workers}")
    if args.status:
        print(status_table(batches, out))
        return
    if args.jobs is not None and not (args.per_seed and args.jobs >= 1):
        raise SystemExit(f"--jobs needs --per_seed and at least 1, got --jobs {args.jobs}"
                         f"{'' if args.per_seed else ' without --per_seed'}")
    if args.per_seed:
        at_once = args.jobs if args.jobs is not None and args.jobs > len(cores) else None
        sys.exit(per_seed(batches, out, Path(args.logs), cores[:args.jobs or len(cores)], args.nice, at_once=at_once))
    jobs = []
    for batch in batches:
        d = batch.run_dir(out)
        now = state(d)
        if now in ("done", "running", "seeds"):
            why = "; its seeds trained on their own: --per_seed trains the rest" if now == "seeds" else ""
            print(f"{d.name}: {now}, skipped{why}", flush=True)
            continue
        jobs.append((batch.command(d, args.workers), Path(args.logs) / f"{d.name}.log"))
    if jobs and (why := trainer_import_error(ROOT)):
        raise SystemExit(why)
    if args.workers == len(cores) > 1:
        # Each batch over all the cores, the next starting on the core its predecessor's
        # smaller worker frees, beside the batches that are running already.
        codes = launch_overlapped(jobs, cores, args.nice, running_elsewhere=writers_here(out))
    else:
        # A batch over workers is given its cores together; train.py pins each worker to one of them.
        slots = [",".join(map(str, cores[i:i + args.workers]))
                 for i in range(0, len(cores) - args.workers + 1, args.workers)]
        codes = launch_all(jobs, slots, args.nice)
    print(status_table(batches, out))
    sys.exit(1 if any(codes.values()) else 0)


if __name__ == "__main__":
    main()
