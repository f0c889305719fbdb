"""train.py as a user runs it: bad input fails fast in one line; a tiny run writes its directory."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from tests.conftest import TINY

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args, timeout=600):
    # Share the in-process tests' compilation cache, so the same programs compile once.
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1")
    return subprocess.run([sys.executable, str(ROOT / "train.py"), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=env)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env", "nope"], "unknown env 'nope'; accepted:"),
        (["--algo", "ppo"], "unknown algo 'ppo'; accepted: stac"),
        (["--num_envs", "0"], "--num_envs must be a positive integer"),
        (["--num_envs", "abc"], "invalid int value: 'abc'"),
        (["--batch_size", "-3"], "--batch_size must be a positive integer"),
        (["--beta", "-0.1"], "--beta must be a finite number >= 0"),
        (["--dropout", "1.0"], "--dropout must be in [0, 1)"),
        (["--gamma", "1.5"], "--gamma must be in [0, 1)"),
        (["--critic_lr", "0"], "--critic_lr must be a finite number > 0"),
        (["--total_steps", "100"], "--total_steps (100) is below --start_steps (10000)"),
        (["--buffer_size", str(10**12), "--total_steps", str(10**12)], "replay buffer of"),
        (["--eval_episodes", str(10**8)], "evaluation batch of 100000000 episodes needs"),
        (["--num_envs", str(10**8)], "batch of 100000000 training envs needs"),
        (["--seed", "-1"], "--seed must be >= 0"),
        (["--polyak", "1.0"], "--polyak must be in [0, 1)"),
        (["--actor_lr", "nan"], "--actor_lr must be a finite number > 0"),
        (["--checkpoint_every", "0"], "--checkpoint_every must be a positive integer"),
        (["--no_such_flag", "1"], "unrecognized arguments: --no_such_flag"),
        (["--out", "{tmp}/a_file/run"], "cannot be created"),
        (["--env", "gym:CartPole-v1"], "Discrete action space"),
        (["--env", "gym:NoSuchEnv-v0"], "unknown Gymnasium env 'NoSuchEnv-v0'"),
        (["--seeds", "0"], "--seeds must be a positive integer"),
        (["--utd", "0.1"], "--utd 0.1 with --num_envs 16 gives 1.6 updates per vector step, which must be a whole "
                           "number >= 1; nearest: --utd 0.0625 (1 per vector step) or 0.125 (2 per vector step)"),
        (["--utd", "0"], "--utd must be a positive number"),
        (["--workers", "0"], "--workers must be a positive integer or auto"),
        (["--sweep", "lr=0.1,0.2"], "--sweep lr: not sweepable"),
        (["--sweep", "dropout=0,2"], "--dropout must be in [0, 1)"),
        (["--loop", "jit"], "unknown loop 'jit'"),
        (["--beta_bandit_arms", "0,1"], "--beta_bandit_arms is a setting of --beta bandit, but --beta is"),
        (["--beta", "bandit", "--beta_auto_rate", "0.02"], "--beta_auto_rate is a setting of --beta auto, but --beta "
                                                           "is bandit"),
    ],
)
def test_bad_input_is_one_line_exit_2(args, message, tmp_path, capsys):
    # In-process (train.main is the whole CLI): a subprocess per case would spend
    # most of its time importing jax; test_bad_input_in_a_real_process covers that path.
    import train

    (tmp_path / "a_file").write_text("not a directory")
    try:
        code = train.main([a.format(tmp=tmp_path) for a in args])
    except SystemExit as exit_:  # argparse's own errors
        code = exit_.code
    err = capsys.readouterr().err
    assert code == 2, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0], err
    assert not list(tmp_path.glob("runs*"))


@pytest.mark.parametrize("args, message", [(["--env", "nope"], "unknown env 'nope'"),
                                           (["--sweep", "lr=0.1"], "--sweep lr: not sweepable")])
def test_bad_input_in_a_real_process_is_one_line_no_traceback(args, message):
    result = run_cli(*args, timeout=120)
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0], result.stderr
    assert "Traceback" not in result.stderr


def test_existing_out_dir_is_refused_and_left_untouched(tmp_path):
    (tmp_path / "keep.txt").write_text("mine")
    result = run_cli("--out", str(tmp_path), timeout=120)
    assert result.returncode == 2 and "already exists" in result.stderr
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]


def test_help_documents_every_flag():
    result = run_cli("--help", timeout=60)
    assert result.returncode == 0
    for flag in ("--env", "--algo", "--num_envs", "--utd", "--total_steps", "--start_steps", "--buffer_size",
                 "--batch_size", "--eval_every", "--eval_episodes", "--seed", "--beta", "--dropout",
                 "--target_entropy", "--out"):
        assert flag in result.stdout, flag


def test_tiny_training_run_writes_run_directory(tmp_path):
    # TINY's settings, so that the programs compiled by test_training are cache hits.
    out = tmp_path / "run"
    flags = ["env", "num_envs", "total_steps", "start_steps", "buffer_size", "batch_size", "eval_every",
             "eval_episodes", "dropout", "beta", "target_entropy", "episode_length", "chunk_steps"]
    args = [x for f in flags for x in (f"--{f}", str(getattr(TINY, f)))]
    args += ["--hidden", ",".join(map(str, TINY.hidden)), "--out", str(out), "--no_progress"]
    result = run_cli(*args)
    assert result.returncode == 0, result.stderr[-2000:]
    for name in ("config.json", "metrics.csv", "summary.json", "checkpoint.msgpack", "learning_curve.png"):
        assert (out / name).is_file(), name
    evals = TINY.total_steps // TINY.eval_every
    assert len((out / "metrics.csv").read_text().strip().splitlines()) == 1 + evals
    # The CLI compiles the evaluation in the background, timed apart from init and chunk.
    summary = json.loads((out / "summary.json").read_text())
    assert summary["evaluation_compile_seconds"] > 0 and summary["compile_seconds"] > 0
