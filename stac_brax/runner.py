"""Drives a run from Python: set up and compile once (:mod:`stac_brax.run_setup`,
:mod:`stac_brax.compiling`), call chunks, evaluate, checkpoint, write.

Python only runs between compiled chunks: it advances the progress bar,
evaluates every ``eval_every`` transitions, and writes the run directory.
Everything between two env steps happens inside the compiled chunk.
"""

from __future__ import annotations

import dataclasses
import errno
import functools
import math
import time
from pathlib import Path
from typing import NamedTuple, Optional

import jax
import numpy as np

from stac_brax import envs
from stac_brax import config as config_lib
from stac_brax import distributed, loggers, provenance, python_loop, replay_buffer, run_io, run_state, sweep
from stac_brax.config import Config, ConfigError
# The steps before training, where a run is set up and compiled; named here too, as the API of one run.
from stac_brax.compiling import BackgroundCompile, Compiled, compile_announced, compile_run  # noqa: F401
from stac_brax.loop import init_loop_state  # noqa: F401
from stac_brax.run_setup import Setup, check_memory, checkpoint_bytes, prepare  # noqa: F401


class RunResult(NamedTuple):
    run_dir: Path
    rows: list  # metrics rows; with several runs, a list of rows per run
    summary: dict
    loop_state: object  # with several runs, every leaf but env_steps has a leading run axis


class DivergenceError(FloatingPointError):
    """A loss, parameter or return became non-finite; the message names it and the step."""


# Checkpoints up to this size are written at every evaluation; larger ones less
# often, so that writing them stays a small share of the run time.
CHECKPOINT_BYTES_PER_EVAL = 256 * 2**20


# Settings that change no compiled program: a reused Setup/Compiled accepts new values.
HOST_SIDE_FIELDS = config_lib.fields_of_kind("host")


def default_checkpoint_every(cfg: Config, state_bytes: int) -> int:
    """Transitions between resume checkpoints: every eval, fewer for big states."""
    return cfg.eval_every * max(1, math.ceil(state_bytes / CHECKPOINT_BYTES_PER_EVAL))


class Share(NamedTuple):
    """One worker's part of a batch (stac_brax.workers): which runs, and its resume file."""

    index: int  # the worker's number
    specs: list  # its sweep.RunSpecs, indexed as in the whole batch


def resume_file(run_dir: Path, share: Optional[Share] = None) -> Path:
    """Where a run (or one worker's share of a batch) keeps its resume checkpoint."""
    return run_io.resume_path(run_dir, None if share is None else share.index)


def train(cfg: Config, out: Optional[str] = None, progress: bool = True, setup: Optional[Setup] = None,
          compiled: Optional[Compiled] = None, write: bool = True, resume: Optional[str] = None,
          overwrite: bool = False, share: Optional[Share] = None, on_chunk=None) -> RunResult:
    """Trains ``cfg`` and writes its run directory; returns rows, summary and final state.

    ``setup`` and ``compiled`` let callers (tests, notebooks) reuse a prepared
    env and agent and their compiled programs (``python_loop.Programs`` for
    ``cfg.loop == "python"``, the per-step reference loop) across runs; only the fields in
    HOST_SIDE_FIELDS (the fields of kind "host": seed, evaluation and checkpoint schedule, output) are then taken from ``cfg``. ``write=False`` writes no run directory.
    ``resume`` continues the run in that directory from its last checkpoint
    (``cfg`` must be the run's stored config); the result equals an
    uninterrupted run's. ``overwrite`` replaces an existing ``out`` directory.

    Several runs (``cfg.seeds`` > 1 or a ``cfg.sweep``) train as one vmapped
    program; the directory then holds the batch's config, summary and resume
    state, and one ordinary run directory per run (named by its RunSpec label).
    A run of a batch that diverges is reported and left out of further rows;
    the others go on.

    ``share``: this process trains only these runs of ``cfg``'s batch, into their
    run directories under an ``out`` that stac_brax.workers has laid out (one run
    alone with its single-run program, several as one vmapped batch); it writes
    neither the batch's config nor its summary. ``on_chunk(env_steps, eval_return)``
    is called after every chunk (eval_return: the latest mean, or None).
    """
    if cfg.loop == "python":
        python_loop.check_supported(cfg)  # before anything slow
    run_dir, saved = _locate(cfg, out, write, resume, overwrite, share)
    progress = progress and distributed.is_lead()
    setup = setup or prepare(cfg)
    if write and share is None and distributed.is_lead():
        if saved is None:
            run_io.check_space(run_dir, checkpoint_bytes(setup), announce=progress)
        else:  # the new resume file is written beside the old one before replacing it
            run_io.check_space(run_dir, run_io.resume_bytes(run_dir), twice=False)
    # The loop is the caller's too: a Setup serves both loops (``compiled`` must match it).
    cfg = dataclasses.replace(setup.cfg, loop=cfg.loop, **{name: getattr(cfg, name) for name in HOST_SIDE_FIELDS})
    # A worker's share is indexed from 0 on its own run axis; labels and seeds stay the batch's.
    specs = [spec._replace(index=i) for i, spec in enumerate(share.specs)] if share else sweep.runs(cfg)
    compiled = compiled or compile_announced(setup._replace(cfg=cfg), announce=progress,
                                             specs=specs if len(specs) > 1 else None)
    if cfg.loop == "python":
        if not isinstance(compiled, python_loop.Programs):
            raise TypeError("--loop python trains with python_loop.Programs (python_loop.compile_programs)")
        compiled = python_loop.for_run(compiled, cfg)  # this run's own time split
    try:
        run, loop_state = _start(cfg, setup, compiled, specs, run_dir, saved, write, share, overwrite)
    except OSError as err:  # config.json, provenance.json, a logger's first file: nothing trained yet
        then = f"continue with: python train.py --resume {run_dir}" if saved is not None else \
            "start it again with --overwrite"
        raise run_io.WriteFailed(f"cannot write {err.filename or 'a run file'}: {run_io.os_reason(err)}; "
                                 f"no training had begun; fix it, then {then}") from None
    del saved  # the restored state lives on in loop_state; the parsed file need not
    bar = _progress_bar(cfg, progress, initial=run.counters.env_steps, runs=len(specs))
    try:
        loop_state = _train_chunks(run, loop_state, bar, on_chunk)
        bar.close()
        for logger in (logger for each in run.loggers.values() for logger in each):
            logger.close()
        summary, result_rows = _write_outputs(run, loop_state)
    except OSError as err:
        bar.close()
        raise run_io.WriteFailed(_write_failure(run, err)) from None
    except KeyboardInterrupt as stop:  # Ctrl-C, or SIGTERM (cli.py turns it into a KeyboardInterrupt)
        bar.close()
        raise run_io.Stopped(_stop_message(run, stop), getattr(stop, "exit_code", 130)) from None
    except DivergenceError as err:
        bar.close()
        _record_divergence(run, err)
        raise
    if progress:
        _print_done(run, summary)
    return RunResult(run_dir, result_rows, summary, loop_state)


@dataclasses.dataclass
class Counters:
    """The host's count of a run's progress; a resume checkpoint stores it beside the loop state."""

    next_eval: int  # transitions at which the next evaluation is due
    next_checkpoint: int  # likewise the next resume checkpoint
    env_steps: int = 0  # transitions collected (per run)
    eval_index: int = 0  # evaluations made: folded into the evaluation key
    train_seconds: float = 0.0
    eval_seconds: float = 0.0
    diverged: dict = dataclasses.field(default_factory=dict)  # run label -> message, for runs of a batch that diverged


@dataclasses.dataclass
class _Run:
    """The driver's host-side view of one training process: what it trains, where, and how far."""

    cfg: Config
    specs: list  # sweep.RunSpec of the runs on this process's run axis
    share: Optional[Share]
    compiled: Compiled
    run_dir: Path
    run_dirs: list  # one run directory per spec
    write: bool  # the run writes files (every process joins their gathers)
    writes: bool  # this process writes them (process 0 of several)
    k_eval: jax.Array
    checkpoint_every: int
    counters: "Counters"  # how far the run is: saved with the state
    rows: list  # metrics rows per run
    loggers: dict  # run directory -> its loggers
    host_env: object = None  # the training env where it steps on the host (checkpoints carry its envs)
    checkpointed: Optional[int] = None  # transitions of the last resume checkpoint on disk (None: none yet)
    summary_metrics: tuple = ()  # the agent's: metrics the summary keeps as final_<name>

    @property
    def batched(self) -> bool:
        return len(self.specs) > 1

    @property
    def diverged(self) -> dict:
        return self.counters.diverged


def _restart_host_episodes(loop_state, env_state, num_envs: int, batched: bool):
    """A restored state continued on host envs, which cannot be put back mid-episode: the
    envs ``init`` has just reset (and the bridge now steps) replace the stored ones, and the
    episodes the checkpoint cut end at its last transitions (truncated)."""
    cut = functools.partial(replay_buffer.truncate_last_rows, count=num_envs)
    buffer = jax.vmap(cut)(loop_state.buffer) if batched else cut(loop_state.buffer)
    return loop_state.replace(env_state=env_state, buffer=buffer)


def _locate(cfg: Config, out, write: bool, resume, overwrite: bool, share) -> tuple:
    """The run directory, and the parsed resume checkpoint (None for a new run); refuses bad ones
    before anything slow."""
    if resume is None:
        run_dir = Path(out or cfg.out or run_io.default_run_dir(cfg))
        if write and share is None:  # with several processes, process 0 checks and all agree
            distributed.on_lead(lambda: run_io.check_writable(run_dir, overwrite=overwrite))
        return run_dir, None
    run_dir = Path(resume)
    if share is None:
        run_state.check_resumable(run_dir, check_lock=distributed.is_lead())
        if write and distributed.is_lead():
            run_io.lock(run_dir)  # now, not after compiling: a second --resume is refused from here on
    return run_dir, run_state.read_run_state(resume_file(run_dir, share))  # a corrupt file fails before compiling


def _start(cfg: Config, setup: Setup, compiled: Compiled, specs: list, run_dir: Path, saved, write: bool,
           share: Optional[Share], overwrite: bool) -> tuple:
    """``(run, loop_state)``: the fresh or restored state, and a new run's directory laid out."""
    writes = write and distributed.is_lead()
    if len(specs) > 1:
        k_init, k_eval = jax.vmap(jax.random.split, out_axes=1)(sweep.run_keys(specs))
    else:  # one run (alone, or a worker's one run of a batch: its config is that run's own)
        k_init, k_eval = jax.random.split(jax.random.key(cfg.seed))
    host_env = setup.env if envs.is_host_env(envs.canonical_name(cfg.env)) else None
    # A host env resumes exactly where the checkpoint saved its envs (MuJoCo), and with
    # new episodes otherwise (Box2D, or a checkpoint of an earlier version).
    exact_host = saved is not None and host_env is not None and saved.get("host_envs") is not None
    host_resume = saved is not None and host_env is not None and not exact_host
    if host_resume:  # new episodes at the resume point, seeded apart from the run's first ones
        fold = functools.partial(jax.random.fold_in, data=saved["progress"]["env_steps"])
        k_init = jax.vmap(fold)(k_init) if len(specs) > 1 else fold(k_init)
    hparams = sweep.stacked_hparams(setup.agent.hparams, specs) if len(specs) > 1 else setup.agent.hparams
    loop_state = compiled.init(k_init, hparams)
    run_dirs = [run_dir / spec.label for spec in specs] if len(specs) > 1 or share else [run_dir]
    state_bytes = sum(x.nbytes for x in jax.tree_util.tree_leaves(loop_state))
    checkpoint_every = cfg.checkpoint_every or default_checkpoint_every(cfg, state_bytes)
    counters = Counters(next_eval=cfg.eval_every, next_checkpoint=checkpoint_every)
    rows = [[] for _ in specs]
    if saved is not None:
        # The host envs init has just reset: kept apart, as the template's big arrays are
        # released while the stored ones replace them.
        fresh_envs = jax.tree_util.tree_map(lambda x: x.copy(), loop_state.env_state) if host_resume else None
        loop_state, progress = run_state.restore_run_state(saved, loop_state, release_template=True)
        counters = Counters(**progress)
        if exact_host:
            try:
                host_env.restore_host_state(saved["host_envs"])
            except ValueError as err:
                raise ConfigError(f"--resume {run_dir}: {err}") from None
        if host_resume:
            loop_state = _restart_host_episodes(loop_state, fresh_envs, cfg.num_envs, batched=len(specs) > 1)
        # Rows written after the checkpoint are recomputed identically.
        rows = [[r for r in run_io.read_metrics_csv(d / "metrics.csv") if r["env_steps"] <= counters.env_steps]
                if (d / "metrics.csv").exists() else [] for d in run_dirs]
    elif writes and share is None:
        run_io.lay_out(run_dir, cfg, specs, overwrite)
    if writes and share is None:
        run_io.lock(run_dir)  # a second process's --resume or --overwrite of it is refused until we end
        provenance.start_segment(run_dir, counters.env_steps, resumed=saved is not None)
    first_step = counters.env_steps + 1 if saved is not None else 0  # events past the checkpoint are redone
    run_loggers = {d: loggers.for_run(cfg, d, r, first_step) if writes else [] for d, r in zip(run_dirs, rows)}
    run = _Run(cfg, specs, share, compiled, run_dir, run_dirs, write, writes, k_eval, checkpoint_every, counters,
               rows, run_loggers, host_env, checkpointed=counters.env_steps if saved is not None else None,
               summary_metrics=setup.agent.summary_metrics)
    return run, loop_state


def _per_run(run: _Run, metrics) -> list:
    """Device metrics (scalars, or (R,) arrays for a batch) -> one dict of floats per run."""
    host = jax.device_get(distributed.host_view(metrics))
    if not run.batched:
        return [{k: float(v) for k, v in host.items()}]
    return [{k: float(v[i]) for k, v in host.items()} for i in range(len(run.specs))]


def _check_finite(run: _Run, metrics_per_run: list, env_steps: int) -> None:
    """The divergence guard: a single run stops; a run of a batch is dropped and the others go on."""
    for spec, metrics in zip(run.specs, metrics_per_run):
        if spec.label in run.diverged:
            continue
        message = _nonfinite_message(metrics, env_steps)
        if message is None:
            continue
        if not run.batched:
            raise DivergenceError(message)
        run.diverged[spec.label] = message
        if distributed.is_lead():
            print(f"run {spec.label} diverged: {message}; the other runs go on", flush=True)
    if run.batched and len(run.diverged) == len(run.specs):
        raise DivergenceError(f"every run diverged; first: {next(iter(run.diverged.values()))}")


def _live_returns(run: _Run) -> list:
    return [r[-1]["eval_return"] for spec, r in zip(run.specs, run.rows) if r and spec.label not in run.diverged]


def _train_chunks(run: _Run, loop_state, bar, on_chunk):
    """Chunk after chunk to total_steps, with the evaluation and checkpoint schedules."""
    counters, cfg = run.counters, run.cfg
    env_steps = counters.env_steps
    while env_steps < cfg.total_steps:
        t = time.perf_counter()
        loop_state, chunk_metrics = run.compiled.chunk(loop_state)
        chunk_metrics = _per_run(run, chunk_metrics)
        new_steps = int(loop_state.env_steps)
        counters.train_seconds += time.perf_counter() - t
        _check_finite(run, chunk_metrics, new_steps)
        bar.update(new_steps - env_steps)
        env_steps = counters.env_steps = new_steps
        if env_steps >= counters.next_eval or env_steps >= cfg.total_steps:
            _evaluation_rows(run, loop_state, chunk_metrics, env_steps)
            if _live_returns(run):
                bar.set_postfix(eval_return=f"{np.mean(_live_returns(run)):.1f}")
        if run.write and (env_steps >= counters.next_checkpoint or env_steps >= cfg.total_steps):
            _checkpoint(run, loop_state, env_steps)
        if on_chunk is not None:
            live = _live_returns(run)
            on_chunk(env_steps, float(np.mean(live)) if live else None)
    return loop_state


def _evaluation_rows(run: _Run, loop_state, chunk_metrics: list, env_steps: int) -> None:
    """Evaluates every run and appends its metrics row (evaluation, the last chunk's training
    metrics, cumulative seconds) through its loggers."""
    counters = run.counters
    t = time.perf_counter()
    fold_in = jax.vmap(jax.random.fold_in, in_axes=(0, None)) if run.batched else jax.random.fold_in
    eval_metrics = _per_run(run, run.compiled.evaluate(loop_state.train, fold_in(run.k_eval, counters.eval_index),
                                                       loop_state.hparams))
    counters.eval_seconds += time.perf_counter() - t
    _check_finite(run, eval_metrics, env_steps)
    counters.eval_index += 1
    counters.next_eval = (env_steps // run.cfg.eval_every + 1) * run.cfg.eval_every
    for spec, run_rows, ev, ch, d in zip(run.specs, run.rows, eval_metrics, chunk_metrics, run.run_dirs):
        if spec.label in run.diverged:
            continue
        ch.pop("nonfinite_params")
        run_rows.append({"env_steps": env_steps, **ev, **ch, "train_seconds": round(counters.train_seconds, 3),
                         "eval_seconds": round(counters.eval_seconds, 3)})
        speed = {"env_steps_per_second": env_steps / max(counters.train_seconds, 1e-9)}
        run.loggers[d] = [logger for logger in run.loggers[d] if _log(logger, run_rows[-1], speed)]



def _log(logger, row: dict, speed: dict) -> bool:
    """Logs ``row``; False for a dashboard logger that failed, which the run then goes on without.
    metrics.csv's failure stops the run (run_io.WriteFailed): it is the run's record."""
    if isinstance(logger, loggers.CSVLogger):
        logger.log(row, speed)
        return True
    try:
        logger.log(row, speed)
        return True
    except Exception as err:  # a dashboard's own errors (network, its files) are of any type
        print(f"{type(logger).__name__} failed ({type(err).__name__}: {err}); going on without it, "
              "metrics.csv keeps every row", flush=True)
        return False


def _last_checkpoint(run: _Run) -> str:
    if run.checkpointed is None:
        due = run.counters.next_checkpoint
        # A stop during the evaluation that precedes the first checkpoint lands past its due point.
        when = "was due at" if run.counters.env_steps >= due else "comes at"
        return f"no resume checkpoint was written yet (the first {when} {due} transitions)"
    return f"the last intact checkpoint holds {run.checkpointed} transitions ({resume_file(run.run_dir, run.share)})"


def _next_step(run: _Run) -> str:
    if run.checkpointed is None:
        return "start it again with --overwrite"
    return f"continue with: python train.py --resume {run.run_dir}"


def _write_failure(run: _Run, err: OSError) -> str:
    """One line: the file, the cause, what is intact, and the command to continue."""
    what = err.filename or "a run file"
    fix = {errno.ENOSPC: "free space", errno.EDQUOT: "free space", errno.EROFS: "make it writable",
           errno.EACCES: "make it writable", errno.EPERM: "make it writable"}.get(err.errno, "fix it")
    return (f"cannot write {what}: {run_io.os_reason(err)}; stopped at {run.counters.env_steps} transitions; "
            f"{_last_checkpoint(run)}, metrics.csv up to its last row; {fix}, then {_next_step(run)}")


def _stop_message(run: _Run, stop: BaseException) -> str:
    name = getattr(stop, "signal_name", "Ctrl-C")
    return f"stopped by {name} at {run.counters.env_steps} transitions; {_last_checkpoint(run)}; {_next_step(run)}"


def _checkpoint(run: _Run, loop_state, env_steps: int) -> None:
    """The resume checkpoint: the whole loop state and the counters."""
    due = run.counters.next_checkpoint
    # The checkpoint holds the counters, so it holds the next one's due point.
    run.counters.next_checkpoint = (env_steps // run.checkpoint_every + 1) * run.checkpoint_every
    host_state = distributed.host_view(loop_state)  # every process joins the gather
    if run.writes:
        host_envs = run.host_env.host_state(host_state.env_state.obs) if hasattr(run.host_env, "host_state") else None
        try:
            run_state.save_run_state(resume_file(run.run_dir, run.share), host_state, dataclasses.asdict(run.counters),
                                     host_envs=host_envs)
        except BaseException:  # not written: the stop message names this one as still due
            run.counters.next_checkpoint = due
            raise
        run.checkpointed = env_steps
        if run.share is None:
            provenance.end_segment(run.run_dir, env_steps)


def _record_divergence(run: _Run, err: DivergenceError) -> None:
    """Each run that stopped on divergence says so in its summary.json (with the transitions and
    times so far): the report leaves it out, and a queue or a --workers resume does not train it
    again, since the same seed diverges alike."""
    if not run.writes:
        return
    for spec, d in zip(run.specs, run.run_dirs):
        summary = {"env_steps": run.counters.env_steps, **_timing(run),
                   "diverged": run.diverged.get(spec.label, str(err))}
        if run.batched or run.share is not None:
            summary = {"label": spec.label, "seed": spec.seed, **dict(spec.settings), **summary}
        try:
            run_io.write_json(d / "summary.json", summary)
        except OSError:  # the divergence is the news; the record of it is a courtesy
            pass


def _timing(run: _Run) -> dict:
    train_seconds, eval_seconds = run.counters.train_seconds, run.counters.eval_seconds
    return {
        "compile_seconds": round(run.compiled.seconds, 2),
        "train_seconds": round(train_seconds, 2),
        "eval_seconds": round(eval_seconds, 2),
        "eval_fraction": round(eval_seconds / max(train_seconds + eval_seconds, 1e-9), 4),
        "checkpoint_every": run.checkpoint_every,
    }


def _write_outputs(run: _Run, loop_state) -> tuple:
    """Each run's summary.json, final checkpoint and curve, then a batch's own; returns
    ``(summary, rows)`` as RunResult reports them."""
    env_steps, timing = run.counters.env_steps, _timing(run)
    final_train = distributed.host_view(loop_state.train)
    summaries = []
    for spec, run_rows, d in zip(run.specs, run.rows, run.run_dirs):
        train_state = jax.tree_util.tree_map(lambda x: x[spec.index], final_train) if run.batched else final_train
        summary = {"env_steps": env_steps, **_return_summary(run_rows, run.summary_metrics), **timing,
                   "env_steps_per_second": round(len(run.specs) * env_steps / max(run.counters.train_seconds, 1e-9),
                                                 1),
                   "updates": int(train_state.num_updates),
                   **run.compiled.summary_fields(run.counters.train_seconds)}
        if run.compiled.devices > 1:
            summary["devices"] = run.compiled.devices
        if run.batched or run.share is not None:
            summary = {"label": spec.label, "seed": spec.seed, **dict(spec.settings), **summary,
                       "runs_in_batch": len(run.specs)}
            if spec.label in run.diverged:
                summary["diverged"] = run.diverged[spec.label]
        summaries.append(summary)
        if run.writes:
            if spec.label not in run.diverged:
                run_io.save_checkpoint(d / "checkpoint.msgpack", train_state)
            run_io.write_json(d / "summary.json", summary)
            if run_rows:
                label = f" ({spec.label})" if run.batched or run.share else ""
                run_io.plot_learning_curve(run_rows, d / "learning_curve.png",
                                           f"{run.cfg.algo.upper()} on {run.cfg.env}{label}")
    if not run.batched or run.share is not None:  # a worker's batch summary is the parent's to write
        if run.writes and run.share is None:
            run_io.unlock(run.run_dir)
        return summaries[0], run.rows[0]
    summary = {"runs": len(run.specs), "env_steps": env_steps, **timing,
               "env_steps_per_second": summaries[0]["env_steps_per_second"],
               "diverged": sorted(run.diverged), "per_run": summaries}
    if run.compiled.devices > 1:
        summary["devices"] = run.compiled.devices
    if run.writes:
        run_io.write_json(run.run_dir / "summary.json", summary)
        from stac_brax import figures

        figures.plot_batch(run.run_dir, run.run_dir / "learning_curves.png")
        run_io.unlock(run.run_dir)
    return summary, run.rows


def _print_done(run: _Run, summary: dict) -> None:
    """The closing line: transitions, final return(s), compile / train / eval seconds."""
    summaries = summary.get("per_run", [summary])
    finals = [s["final_eval_return"] for s in summaries if "diverged" not in s and s["final_eval_return"] is not None]
    final_text = (f"final eval return {finals[0]:.1f}" if not run.batched else
                  f"{len(run.specs)} runs, final eval return {np.mean(finals):.1f} +- {np.std(finals):.1f}"
                  if finals else "every run diverged")
    timing, rate = _timing(run), summaries[0]["env_steps_per_second"]
    devices = run.compiled.devices
    split = f"; {run.compiled.describe(summary)}" if run.compiled.loop == "python" else ""
    print(
        f"done{' (python loop)' if split else ''}: {run.counters.env_steps} transitions, {final_text}; "
        f"compile {timing['compile_seconds']:.0f}s, train {timing['train_seconds']:.0f}s "
        f"({rate:.0f} env-steps/s{split}), eval {timing['eval_seconds']:.0f}s "
        f"({100 * timing['eval_fraction']:.1f}% of run time)"
        + (f"; {devices} devices" if devices > 1 else "")
        + (f"; run directory {run.run_dir}" if run.write else "")
    )


def _return_summary(rows: list[dict], final_metrics: tuple = ()) -> dict:
    """Final and run-average eval return, and the last value of each of ``final_metrics`` as
    ``final_<name>`` (the hyperparameters an agent learns, ``Agent.summary_metrics``)."""
    if not rows:
        return {"final_eval_return": None, "final_eval_return_std": None, "mean_eval_return": None}
    summary = {"final_eval_return": rows[-1]["eval_return"], "final_eval_return_std": rows[-1]["eval_return_std"],
               "mean_eval_return": float(np.mean([r["eval_return"] for r in rows]))}
    summary.update({f"final_{name}": rows[-1][name] for name in final_metrics if name in rows[-1]})
    return summary


def _nonfinite_message(metrics: dict, env_steps: int) -> Optional[str]:
    """Names the first non-finite metric (or the parameters), None if all are finite."""
    if metrics.get("nonfinite_params", 0.0) != 0.0:
        return (f"network parameters became non-finite before {env_steps} transitions; "
                "run stopped, last good checkpoint kept")
    for name, value in metrics.items():
        if not math.isfinite(value):
            return f"{name} became {value} before {env_steps} transitions; run stopped, last good checkpoint kept"
    return None


def _progress_bar(cfg: Config, enabled: bool, initial: int = 0, runs: int = 1):
    from tqdm.auto import tqdm

    desc = f"{cfg.algo} {cfg.env}" + (f" x{runs} runs" if runs > 1 else "") + (
        " (python loop)" if cfg.loop == "python" else "")
    return tqdm(total=cfg.total_steps, initial=initial, unit="step", unit_scale=True, disable=not enabled,
                desc=desc, dynamic_ncols=True)
