"""--workers: a batch of runs spread over pinned worker processes, one run directory."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

import train
from stac_brax import run_io, runner, workers
from stac_brax.config import ConfigError, validate
from tests.conftest import TINY, without_timings

REPO = Path(__file__).resolve().parents[1]
TINY_FLAGS = ["--env", TINY.env, "--num_envs", str(TINY.num_envs), "--total_steps", str(TINY.total_steps),
              "--start_steps", str(TINY.start_steps), "--buffer_size", str(TINY.buffer_size),
              "--batch_size", str(TINY.batch_size), "--eval_every", str(TINY.eval_every),
              "--eval_episodes", str(TINY.eval_episodes), "--hidden", "32,32", "--dropout", str(TINY.dropout),
              "--beta", str(TINY.beta), "--target_entropy", str(TINY.target_entropy),
              "--episode_length", str(TINY.episode_length), "--chunk_steps", str(TINY.chunk_steps)]
two_cores = pytest.mark.skipif(len(workers.usable_cores()) < 2, reason="needs 2 CPU cores for 2 pinned workers")


def test_shares_and_cores_split_evenly():
    assert workers.split(list(range(5)), 2) == [[0, 1, 2], [3, 4]]
    assert workers.split(list(range(4)), 4) == [[0], [1], [2], [3]]
    assert workers.xla_flags_for(1) == "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    assert workers.xla_flags_for(3, "--foo") == "--foo"


def test_bad_worker_counts_are_refused_in_one_line(monkeypatch):
    monkeypatch.setattr(workers, "usable_cores", lambda: [0, 1])
    batch = dataclasses.replace(TINY, seeds=3)
    for value, message in (("4", "the batch has 3 runs"), ("3", "may use 2 CPU cores")):
        with pytest.raises(ConfigError, match=message) as err:
            workers.count(dataclasses.replace(batch, workers=value))
        assert "\n" not in str(err.value)
    assert workers.count(dataclasses.replace(batch, workers="auto")) == 2
    assert workers.count(dataclasses.replace(TINY, workers="auto")) == 1  # one run: no worker process
    for bad in ("0", "-1", "two", "1.5"):
        with pytest.raises(ConfigError, match="--workers must be a positive integer or auto"):
            validate(dataclasses.replace(TINY, workers=bad))
    with pytest.raises(ConfigError, match="--workers runs the fused loop"):
        validate(dataclasses.replace(TINY, workers="2", loop="python"))


def test_a_run_that_diverged_is_finished_and_left_out_of_the_batch_summary(tmp_path):
    from stac_brax import sweep

    cfg = dataclasses.replace(TINY, seeds=3, workers="3", out=str(tmp_path))
    specs = sweep.runs(cfg)
    timing = {"compile_seconds": 1.0, "train_seconds": 10.0, "eval_seconds": 2.0}
    for spec, ret in zip(specs, (5.0, None, 7.0)):
        (tmp_path / spec.label).mkdir()
        run_io.write_json(tmp_path / spec.label / "config.json", spec.config(cfg).to_dict())
        summary = {"label": spec.label, "seed": spec.seed, "env_steps": cfg.total_steps, **timing,
                   "final_eval_return": ret}
        if ret is None:  # what runner._record_divergence writes for a run that stopped on divergence
            summary = {"label": spec.label, "seed": spec.seed, "env_steps": 400, **timing, "diverged": "nan at 400"}
        run_io.write_json(tmp_path / spec.label / "summary.json", summary)
        run_io.write_metrics_csv(tmp_path / spec.label / "metrics.csv",
                                 [{"env_steps": 400 if ret is None else cfg.total_steps, "eval_return": ret or 0.0}])
    assert workers._finished(cfg, tmp_path, specs)  # a rerun of the diverged seed would diverge alike
    summary = workers.write_batch_summary(cfg, tmp_path, specs)
    assert summary["diverged"] == [specs[1].label] and workers.final_returns(summary) == (6.0, 1.0)
    assert (tmp_path / "learning_curves.png").stat().st_size > 0
    for spec in (specs[0], specs[2]):  # every run diverged: no batch summary
        run_io.write_json(tmp_path / spec.label / "summary.json", {"label": spec.label, "env_steps": 400,
                                                                  **timing, "diverged": "nan at 400"})
    with pytest.raises(FloatingPointError, match="every run diverged; first: nan at 400"):
        workers.write_batch_summary(cfg, tmp_path, specs)


def test_cli_refuses_more_workers_than_runs(capsys):
    assert train.main(TINY_FLAGS + ["--seeds", "2", "--workers", "3", "--out", "/nonexistent/x"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("train.py: error: --workers 3: the batch has 2 runs") and "\n" not in err


def _rows(path):
    return without_timings(run_io.read_metrics_csv(path))


@pytest.mark.slow  # minutes of training on 2 cores: `pytest -m slow`
@two_cores
def test_killed_worker_stops_all_resume_finishes_and_each_seed_matches_its_single_run(
        tiny_run, tiny_setup, tiny_compiled, tmp_path):
    """Two workers, one seed each. Worker 1 dies (SIGKILL, as if OOM-killed) while worker 0 has
    finished: the run stops with one line naming it; --resume completes both. A worker holding
    one run trains it with the single-run program: bit for bit ``--seed s`` alone."""
    out = tmp_path / "batch"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    parent = subprocess.Popen([sys.executable, str(REPO / "train.py"), *TINY_FLAGS, "--seeds", "2", "--workers", "2",
                               "--out", str(out), "--no_progress"], stderr=subprocess.PIPE, env=env, cwd=tmp_path)
    deadline = time.time() + 120
    children = []
    while len(children) < 2 and time.time() < deadline:
        children = psutil.Process(parent.pid).children()
        time.sleep(0.05)
    assert len(children) == 2, "the workers did not start"
    # Worker 1 is held before it trains; worker 0 finishes; then worker 1 dies.
    victim = next(c for c in children if c.cmdline()[-1] == "1")
    victim.send_signal(signal.SIGSTOP)
    # Worker 0 compiles and trains meanwhile: minutes on a loaded 2-core machine.
    deadline = time.time() + 600
    while not (out / "seed0" / "summary.json").exists() and time.time() < deadline:
        time.sleep(0.1)
    assert (out / "seed0" / "summary.json").exists(), "worker 0 did not finish in 600 s"
    victim.send_signal(signal.SIGKILL)
    _, err = parent.communicate(timeout=120)
    err = err.decode().strip().splitlines()
    assert parent.returncode == 1
    assert err[-1].startswith("train.py: worker 1 (seed1) was killed by signal 9"), err[-1]
    assert f"--resume {out}" in err[-1]
    assert not (out / "summary.json").exists()  # the batch is not done

    assert train.main(["--resume", str(out), "--no_progress"]) == 0
    seed1 = runner.train(dataclasses.replace(TINY, seed=1), progress=False, setup=tiny_setup,
                         compiled=tiny_compiled, write=False)
    assert _rows(out / "seed0" / "metrics.csv") == without_timings(tiny_run.rows)
    assert _rows(out / "seed1" / "metrics.csv") == without_timings(seed1.rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"] == 2 and summary["workers"] == 2 and summary["diverged"] == []
    assert [s["label"] for s in summary["per_run"]] == ["seed0", "seed1"]
    assert json.loads((out / "config.json").read_text())["workers"] == "2"
    assert (out / "learning_curves.png").stat().st_size > 0
    segments = json.loads((out / "provenance.json").read_text())["segments"]
    assert len(segments) == 2 and segments[-1]["last_transition"] == TINY.total_steps
