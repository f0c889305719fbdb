"""One compiled run per core: a batch of runs spread over worker processes.

On a CPU machine one training program barely uses a second core, while two
programs pinned one per core run side by side at nearly twice the total speed
(docs/performance.md). ``--workers K`` therefore splits a ``--seeds``/``--sweep``
batch into K contiguous shares of runs. Worker ``i`` is a fresh Python process
pinned to its own share of the cores (``os.sched_setaffinity``, which XLA's CPU
thread pool follows; on a single core Eigen's threads are off too); it trains its runs as one program (one run
alone with the single-run program, several as a vmapped batch) into their
``<label>/`` directories of the one run directory, with its own resume file.
The parent lays out the directory, shows one progress bar, and when every
worker is done writes the batch's summary and curves, as a single process would.

A worker that fails, or Ctrl-C, stops every worker; each keeps its last
checkpoint, and ``train.py --resume DIR`` resumes them all.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import selectors
import signal
import subprocess
import sys
from pathlib import Path
from typing import Optional

from stac_brax import provenance, run_io, run_state, sweep
from stac_brax.config import Config, ConfigError, requested_workers

PROGRESS_PREFIX = "@progress "  # a worker's stdout line: the prefix and a JSON object
DIVERGED_EXIT = 3  # train.py's exit code for a run whose numbers became non-finite
LOG_NAME = "worker{index}.log"


def usable_cores() -> list:
    """The CPU cores this process may run on."""
    return sorted(os.sched_getaffinity(0))


def count(cfg: Config, runs: Optional[int] = None) -> int:
    """How many worker processes ``cfg`` asks for (``auto``: one per usable core, at most one per run).

    Raises ConfigError, in one line, for more workers than runs or than usable cores.
    """
    runs = sweep.num_runs(cfg) if runs is None else runs
    workers = requested_workers(cfg)
    cores = len(usable_cores())
    if workers is None:
        return max(1, min(cores, runs))
    if workers > runs:
        raise ConfigError(f"--workers {workers}: the batch has {runs} run{'s' if runs != 1 else ''} "
                          f"(--seeds times the --sweep grid); use at most {runs}, or auto")
    if workers > cores:
        raise ConfigError(f"--workers {workers}: this process may use {cores} CPU core{'s' if cores != 1 else ''}; "
                          f"use at most {cores}, or auto")
    return workers


def split(items: list, parts: int) -> list:
    """``items`` in ``parts`` contiguous shares whose sizes differ by at most one."""
    base, extra = divmod(len(items), parts)
    shares, start = [], 0
    for i in range(parts):
        end = start + base + (1 if i < extra else 0)
        shares.append(items[start:end])
        start = end
    return shares


def xla_flags_for(cores: int, inherited: str = "") -> str:
    """XLA_FLAGS for a worker on ``cores`` cores: on one core, Eigen's threads off (the setting the
    pinned benchmarks measured); XLA's own thread pool follows the process's CPU affinity."""
    flags = [inherited] if inherited else []
    if cores == 1:
        flags.append("--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
    return " ".join(flags)


def train(cfg: Config, run_dir: Path, progress: bool = True, resume: bool = False,
          overwrite: bool = False, checkpoint_bytes: Optional[int] = None) -> dict:
    """Trains ``cfg``'s batch over :func:`count` workers; returns the batch summary.

    ``cfg``: a resolved, validated config (its ``workers`` field gives the count).
    With ``resume`` the workers continue from their resume files in ``run_dir``.
    ``checkpoint_bytes``: what the batch's checkpoints need on disk (runner.checkpoint_bytes),
    checked against the free space before any worker starts.
    """
    specs = sweep.runs(cfg)
    # A resumed batch keeps the split it was started with, whatever the cores now.
    workers = int(cfg.workers) if resume else count(cfg, len(specs))
    cfg = dataclasses.replace(cfg, workers=str(workers))  # stored resolved, so --resume splits alike
    shares = split(specs, workers)
    if not resume:
        run_io.check_writable(run_dir, overwrite=overwrite)
        if checkpoint_bytes is not None:
            run_io.check_space(run_dir, checkpoint_bytes, announce=progress)
        run_io.lay_out(run_dir, cfg, specs, overwrite)
    else:
        run_io.check_not_locked(run_dir, "--resume")
        run_io.check_space(run_dir, run_io.resume_bytes(run_dir), twice=False)
    run_io.lock(run_dir)
    provenance.start_segment(run_dir, _resumed_from(run_dir, workers) if resume else 0, resumed=resume)
    cores = split(usable_cores(), workers)
    if progress:
        print(f"{workers} workers, {len(specs)} runs, cores {' | '.join(','.join(map(str, c)) for c in cores)}: "
              f"each compiles its program first (worker logs: {run_dir}/worker*.log)", flush=True)
    # On --resume, a worker whose runs all finished is not started again, and one stopped
    # before its first checkpoint starts its runs afresh.
    todo = [i for i in range(workers) if not (resume and _finished(cfg, run_dir, shares[i]))]
    procs = [_start(run_dir, i, cores[i], resume and run_state.existing_resume_path(run_io.resume_path(run_dir, i)) is not None)
             for i in todo]
    try:
        diverged = _watch(cfg, procs, [shares[i] for i in todo], run_dir, progress, indices=todo)
    except KeyboardInterrupt as stop:  # Ctrl-C, or SIGTERM (cli.py)
        _stop(procs)
        raise run_io.Stopped(f"stopped by {getattr(stop, 'signal_name', 'Ctrl-C')}; every worker keeps its last "
                             f"checkpoint: python train.py --resume {run_dir}",
                             getattr(stop, "exit_code", 130)) from None
    except BaseException:
        _stop(procs)
        raise
    summary = _finish(cfg, run_dir, specs, diverged, progress)
    run_io.unlock(run_dir)
    return summary


def _resumed_from(run_dir: Path, workers: int) -> int:
    """The transition the slowest worker's checkpoint holds (0 if one has none)."""
    paths = [run_state.existing_resume_path(run_io.resume_path(run_dir, i)) for i in range(workers)]
    if None in paths:
        return 0
    return min(run_state.read_run_state(path)["progress"]["env_steps"] for path in paths)  # npz: header only


def is_worker_batch(run_dir: Path) -> bool:
    """Whether ``run_dir`` is a --workers batch (it has workers' resume files)."""
    return run_state.has_worker_resume_files(run_dir)


def _finished(cfg: Config, run_dir: Path, share: list) -> bool:
    """Whether every run of a share wrote its final summary (the last vector step may overshoot), or
    one saying it diverged (a rerun of the same seed diverges alike)."""
    for spec in share:
        path = run_dir / spec.label / "summary.json"
        summary = json.loads(path.read_text()) if path.is_file() else {}
        if summary.get("env_steps", 0) < cfg.total_steps and "diverged" not in summary:
            return False
    return True


def _start(run_dir: Path, index: int, cores: list, resume: bool) -> subprocess.Popen:
    env = dict(os.environ, XLA_FLAGS=xla_flags_for(len(cores), os.environ.get("XLA_FLAGS", "")))
    log = open(run_dir / LOG_NAME.format(index=index), "ab")
    # Pinned before anything is imported, so that XLA's threads start on the worker's cores.
    launcher = (f"import os, runpy, sys; os.sched_setaffinity(0, {sorted(cores)!r}); "
                "runpy.run_module('stac_brax.workers', run_name='__main__')")
    command = [sys.executable, "-c", launcher, str(run_dir), str(index)] + (["--resume"] if resume else [])
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=log, env=env)
    log.close()
    proc.cores = cores
    return proc


def _stop(procs: list) -> None:
    """Ends every worker still running (each keeps its last checkpoint on disk)."""
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    for proc in procs:
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _watch(cfg: Config, procs: list, shares: list, run_dir: Path, progress: bool, indices: list) -> dict:
    """Follows the workers' progress lines until all have exited; returns {worker: message} of
    workers whose runs diverged. Raises WorkerError when a worker fails. ``indices``: the
    worker numbers of ``procs``."""
    from tqdm.auto import tqdm

    runs = sum(len(s) for s in shares)
    bar = tqdm(total=cfg.total_steps, unit="step", unit_scale=True, disable=not progress, dynamic_ncols=True,
               desc=f"{cfg.algo} {cfg.env} x{runs} runs, {len(procs)} workers")
    steps, returns, diverged = [0] * len(procs), [None] * len(procs), {}
    selector = selectors.DefaultSelector()
    for i, proc in enumerate(procs):
        selector.register(proc.stdout, selectors.EVENT_READ, i)
    open_pipes = len(procs)
    while open_pipes:
        for item, _ in selector.select():
            i = item.data
            line = item.fileobj.readline()
            if not line:
                selector.unregister(item.fileobj)
                open_pipes -= 1
                code = procs[i].wait()
                if code == DIVERGED_EXIT:
                    diverged[indices[i]] = _last_line(run_dir, indices[i])
                elif code != 0:
                    bar.close()
                    raise WorkerError(_failure(run_dir, indices[i], code, shares[i]))
                continue
            text = line.decode(errors="replace").strip()
            if text and not text.startswith(PROGRESS_PREFIX):
                bar.write(f"worker {indices[i]}: {text}")
            elif text.startswith(PROGRESS_PREFIX):
                report = json.loads(text[len(PROGRESS_PREFIX):])
                steps[i], returns[i] = report["env_steps"], report["eval_return"]
                bar.update(min(steps) - bar.n)
                live = [r for r in returns if r is not None]
                if live:
                    bar.set_postfix(eval_return=f"{sum(live) / len(live):.1f}", refresh=False)
    bar.close()
    return diverged


class WorkerError(RuntimeError):
    """A worker process failed; the message (one line) names it, its runs and its last words."""


def _last_line(run_dir: Path, index: int) -> str:
    lines = [ln for ln in (run_dir / LOG_NAME.format(index=index)).read_text(errors="replace").splitlines()
             if ln.strip()]
    return lines[-1].strip() if lines else "no output"


def _failure(run_dir: Path, index: int, code: int, share: list) -> str:
    how = f"was killed by signal {-code}" if code < 0 else f"exited with code {code}"
    labels = ", ".join(spec.label for spec in share)
    return (f"worker {index} ({labels}) {how}: {_last_line(run_dir, index)}; every worker was stopped and keeps "
            f"its last checkpoint: python train.py --resume {run_dir}")


def write_batch_summary(cfg: Config, run_dir: Path, specs: list, diverged: Optional[dict] = None,
                        concurrent: bool = True) -> dict:
    """Writes the batch's summary.json and learning_curves.png from its runs' own summaries; returns the summary.

    ``cfg``: the batch's config; ``specs``: its runs (:func:`sweep.runs`), each in ``run_dir/<label>``.
    ``concurrent``: whether the runs trained at the same time (then the batch gets an
    ``env_steps_per_second`` over all of them); runs trained one after another, as separate
    processes, get none. Raises FloatingPointError when every run diverged (no run wrote a
    summary, or every summary says so).
    """
    from stac_brax import figures

    diverged = diverged or {}
    per_run = [json.loads((run_dir / spec.label / "summary.json").read_text()) for spec in specs
               if (run_dir / spec.label / "summary.json").is_file()]
    if all("diverged" in s for s in per_run):
        first = next(iter(diverged.values()), None) or next((s["diverged"] for s in per_run), "no summary written")
        raise FloatingPointError(f"every run diverged; first: {first}")
    labels = [s["label"] for s in per_run if "diverged" in s]
    labels += [spec.label for spec in specs if not (run_dir / spec.label / "summary.json").is_file()]
    timing = {name: max(s[name] for s in per_run) for name in ("compile_seconds", "train_seconds", "eval_seconds")}
    summary = {"runs": len(specs), "workers": int(cfg.workers) if concurrent else len(specs),
               "env_steps": cfg.total_steps, **timing}
    if concurrent:
        summary["env_steps_per_second"] = round(len(specs) * cfg.total_steps / max(timing["train_seconds"], 1e-9), 1)
    summary.update({"diverged": sorted(labels), "per_run": per_run})
    run_io.write_json(run_dir / "summary.json", summary)
    figures.plot_batch(run_dir, run_dir / "learning_curves.png")
    return summary


def final_returns(summary: dict) -> tuple:
    """Mean and std over the batch's runs that did not diverge of their final eval return."""
    finals = [s["final_eval_return"] for s in summary["per_run"]
              if "diverged" not in s and s["final_eval_return"] is not None]
    mean = sum(finals) / len(finals) if finals else math.nan
    std = math.sqrt(sum((x - mean) ** 2 for x in finals) / len(finals)) if finals else math.nan
    return mean, std


def _finish(cfg: Config, run_dir: Path, specs: list, diverged: dict, progress: bool) -> dict:
    """The batch's summary.json and learning_curves.png from the runs' own summaries."""
    for index, message in sorted(diverged.items()):
        print(f"worker {index}: {message}", flush=True)
    summary = write_batch_summary(cfg, run_dir, specs, diverged)
    provenance.end_segment(run_dir, cfg.total_steps)
    if progress:
        mean, std = final_returns(summary)
        print(f"done: {cfg.total_steps} transitions x {len(specs)} runs on {cfg.workers} workers, final eval return "
              f"{mean:.1f} +- {std:.1f}; slowest worker: compile {summary['compile_seconds']:.0f}s, train "
              f"{summary['train_seconds']:.0f}s ({summary['env_steps_per_second']:.0f} env-steps/s in all); "
              f"run directory {run_dir}", flush=True)
    return summary


def worker_main(run_dir: str, index: int, resume: bool) -> int:
    """Worker ``index`` of the batch laid out in ``run_dir``: trains its share, reports progress."""
    from stac_brax import compile_cache, runner

    compile_cache.enable()
    run_dir = Path(run_dir)
    cfg = run_io.load_config(run_dir)
    share = split(sweep.runs(cfg), int(cfg.workers))[index]
    # One run alone trains with its own single-run config (and program), as train.py --seed s would.
    own = share[0].config(cfg) if len(share) == 1 else cfg
    own = dataclasses.replace(own, workers="1")

    def report(env_steps, eval_return):
        print(PROGRESS_PREFIX + json.dumps({"env_steps": env_steps, "eval_return": eval_return}), flush=True)

    try:
        runner.train(own, out=str(run_dir), progress=False, resume=str(run_dir) if resume else None,
                     share=runner.Share(index, share), on_chunk=report)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except FloatingPointError as err:
        print(f"diverged: {err}", file=sys.stderr)
        return DIVERGED_EXIT
    except run_io.WriteFailed as err:  # its line is the one the parent reports
        print(err, file=sys.stderr)
        return err.exit_code
    return 0


if __name__ == "__main__":
    args = sys.argv[1:]
    sys.exit(worker_main(args[0], int(args[1]), "--resume" in args[2:]))
