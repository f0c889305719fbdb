"""python -m stac_brax.evaluate on the checkpoint of a short TINY run: metrics, video, plot, bad input.

One TINY run (module-scoped) and one CLI process with --video and --plot are
shared by every test; the in-process evaluation compiles the same program as
the CLI, so the two share one entry of the persistent compilation cache.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from stac_brax import evaluate, video
from stac_brax.eval_rollouts import make_evaluate
from tests.conftest import TINY

EPISODES = TINY.eval_episodes
NO_RENDERER = 3  # evaluate's exit code when no OpenGL backend works


@pytest.fixture(scope="module")
def run_dir(tiny_run, tmp_path_factory):
    # A copy of the session's TINY run, so eval.json and plots land in a private directory.
    copy = tmp_path_factory.mktemp("eval_runs") / "tiny"
    shutil.copytree(tiny_run.run_dir, copy)
    return copy


@pytest.fixture(scope="module")
def loaded(run_dir):
    return evaluate.load_run(run_dir, EPISODES, deterministic=True)


@pytest.fixture(scope="module")
def evaluation(loaded):
    return evaluate.evaluate_run(loaded, seed=TINY.seed)


def _run_cli(*args, cwd):
    # Share the in-process tests' compilation cache; run in a scratch cwd, where
    # MuJoCo may leave its MUJOCO_LOG.TXT.
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1")
    return subprocess.run([sys.executable, "-m", "stac_brax.evaluate", *map(str, args)], capture_output=True,
                          text=True, timeout=600, cwd=cwd, env=env)


@pytest.fixture(scope="module")
def cli(run_dir, tmp_path_factory):
    """The CLI as a user runs it, with --video and --plot; without --video where nothing renders."""
    scratch = tmp_path_factory.mktemp("eval_cli")
    video = scratch / "episode.mp4"
    result = _run_cli(run_dir, "--episodes", EPISODES, "--video", video, "--plot", cwd=scratch)
    no_video = None
    if result.returncode == NO_RENDERER:
        no_video = result.stderr.strip()
        result = _run_cli(run_dir, "--episodes", EPISODES, "--plot", cwd=scratch)
    assert result.returncode == 0, result.stderr
    return {"result": result, "video": video, "no_video": no_video,
            "record": json.loads((run_dir / "eval.json").read_text())}


def _copy_run(run_dir, dest):
    dest.mkdir()
    for name in ("config.json", "checkpoint.msgpack"):
        shutil.copy(run_dir / name, dest / name)
    return dest


# -- evaluation ------------------------------------------------------------------

def test_cli_prints_return_and_value_error_and_writes_eval_json(cli, evaluation, run_dir):
    out = cli["result"].stdout
    assert f"{EPISODES} episodes (deterministic" in out and "return" in out and "+-" in out
    assert "value-estimation error" in out
    assert "Traceback" not in cli["result"].stderr
    record = cli["record"]
    assert record["episodes"] == EPISODES and record["mode"] == "deterministic" and record["seed"] == TINY.seed
    assert len(record["episode_returns"]) == EPISODES
    assert record["eval_return"] == pytest.approx(np.mean(record["episode_returns"]), rel=1e-6)
    assert record["eval_return_std"] == pytest.approx(np.std(record["episode_returns"]), rel=1e-5, abs=1e-5)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert record["checkpoint_updates"] == summary["updates"]
    # Another process, the same compiled program and key: the same numbers.
    for name, value in evaluation.metrics.items():
        assert record[name] == pytest.approx(value, rel=1e-6, abs=1e-6), name


def test_metrics_are_those_of_training_evaluation(loaded, evaluation):
    """The CLI's batch is training's evaluate (same rollout, same metrics, same key)."""
    train_eval = jax.jit(make_evaluate(loaded.cfg, loaded.env, loaded.agent))
    expected = jax.device_get(train_eval(loaded.train, jax.random.key(TINY.seed), loaded.agent.hparams))
    assert set(expected) == set(evaluation.metrics)
    for name, value in expected.items():
        assert evaluation.metrics[name] == pytest.approx(float(value), rel=1e-6, abs=1e-6), name
    assert all(np.isfinite(list(evaluation.metrics.values())))


def test_dropout_on_samples_actions(run_dir, evaluation, tmp_path, capsys):
    copy = _copy_run(run_dir, tmp_path / "run")
    assert evaluate.main([str(copy), "--dropout-on", "--episodes", str(EPISODES)]) == 0
    assert "(dropout-on, seed" in capsys.readouterr().out
    record = json.loads((copy / "eval.json").read_text())
    assert record["mode"] == "dropout-on" and record["video"] is None and record["plot"] is None
    assert np.isfinite(record["eval_return"]) and np.isfinite(record["value_error"])
    # Sampled actions change the visited states, hence the critic's values.
    assert record["episode_value_errors"] != evaluation.stats["value_error"].tolist()


def test_a_failed_write_of_eval_json_is_one_line_exit_1(run_dir, evaluation, tmp_path, capsys, monkeypatch):
    import errno

    from stac_brax import run_io

    copy = _copy_run(run_dir, tmp_path / "run")
    before = sorted(p.name for p in copy.iterdir())
    original = run_io.atomic_write

    def full_disk(path, write):
        if Path(path).name == "eval.json":
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return original(path, write)

    monkeypatch.setattr(run_io, "atomic_write", full_disk)
    assert evaluate.main([str(copy), "--episodes", str(EPISODES)]) == 1
    err = capsys.readouterr().err.strip()
    assert err == (f"evaluate: error: cannot write {copy / 'eval.json'}: no space left on the device; the run "
                   "directory's own files are unchanged; fix it and run the command again")
    assert sorted(p.name for p in copy.iterdir()) == before


# -- plot --------------------------------------------------------------------------

def _numpy_soft_returns(reward, log_prob, gamma, alpha):
    """G_t = r_t + gamma (G_{t+1} - alpha log pi_{t+1}), G_{L-1} = r_{L-1}, for one episode."""
    g = np.zeros(len(reward))
    g[-1] = reward[-1]
    for t in range(len(reward) - 2, -1, -1):
        g[t] = reward[t] + gamma * (g[t + 1] - alpha * log_prob[t + 1])
    return g


def test_episode_series_are_episode_zero(evaluation):
    s = evaluate.episode_series(evaluation, 0)
    length = int(evaluation.stats["length"][0])
    assert 0 < length <= TINY.episode_length and len(s["t"]) == length
    assert evaluation.traj.alive[:length, 0].min() == 1 and evaluation.traj.alive[length:, 0].sum() == 0
    np.testing.assert_array_equal(s["mu"], evaluation.traj.mu[:length, 0])
    np.testing.assert_array_equal(s["sigma"], evaluation.traj.sigma[:length, 0])
    assert (s["sigma"] > 0).all()
    expected_g = _numpy_soft_returns(s["reward"], s["log_prob"], evaluation.gamma, evaluation.alpha)
    np.testing.assert_allclose(s["soft_return"], expected_g, rtol=1e-4, atol=1e-3)
    assert s["reward"].sum() == pytest.approx(evaluation.stats["return"][0])
    assert np.mean(s["mu"] - s["soft_return"]) == pytest.approx(evaluation.stats["value_error"][0], rel=1e-4)


def test_plot_file_and_plotted_series_match_the_episode(cli, run_dir, evaluation):
    png = run_dir / "eval_episode.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cli["record"]["plot"] == str(png)
    series = evaluate.episode_series(evaluation, 0)
    # The CSV beside the PNG holds the plotted data: the CLI's episode 0.
    table = np.genfromtxt(run_dir / "eval_episode.csv", delimiter=",", names=True)
    assert list(table.dtype.names) == list(series)
    for name, values in series.items():
        np.testing.assert_allclose(table[name], values, rtol=1e-6, atol=1e-6, err_msg=name)

    import matplotlib.pyplot as plt

    fig = evaluate.episode_figure(series, "test")
    try:
        ax_v, ax_r = fig.axes
        lines = {line.get_label(): line for ax in fig.axes for line in ax.lines}
        np.testing.assert_array_equal(lines["critic mu(s_t, a_t)"].get_ydata(), series["mu"])
        np.testing.assert_array_equal(lines["realised soft return G_t"].get_ydata(), series["soft_return"])
        np.testing.assert_array_equal(lines["reward r_t"].get_ydata(), series["reward"])
        np.testing.assert_array_equal(lines["reward r_t"].get_xdata(), series["t"])
        (band,) = ax_v.collections
        ys = band.get_paths()[0].vertices[:, 1]
        mu, sigma = series["mu"], series["sigma"]
        assert np.isin(np.float64(mu + sigma), ys).all() and np.isin(np.float64(mu - sigma), ys).all()
    finally:
        plt.close(fig)


# -- video -------------------------------------------------------------------------

@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # imageio's ffmpeg reader: fork+exec
def test_video_has_one_frame_per_step_at_the_env_rate(cli, loaded):
    if cli["no_video"]:
        pytest.skip(f"no rendering backend here: {cli['no_video']}")
    import imageio.v3 as iio

    frames = iio.imread(cli["video"], plugin="FFMPEG", index=None)
    length = cli["record"]["episode_lengths"][0]
    assert frames.shape == (length, 240, 320, 3)
    assert frames.std() > 0  # not a blank image
    assert iio.immeta(cli["video"], plugin="FFMPEG")["fps"] == pytest.approx(1.0 / float(loaded.env.dt), rel=1e-3)
    assert f"({length} frames of 320x240" in cli["result"].stdout
    assert cli["record"]["video"] == str(cli["video"])


def test_gif_keeps_frames_of_at_least_20ms(tmp_path):
    import imageio.v3 as iio

    frames = np.random.default_rng(0).integers(0, 255, (10, 16, 24, 3), dtype=np.uint8)
    video.write_video(tmp_path / "a.gif", frames, dt=0.04)  # 40 ms: every frame
    assert iio.imread(tmp_path / "a.gif", index=None).shape[:3] == (10, 16, 24)
    assert iio.immeta(tmp_path / "a.gif", index=0)["duration"] == 40
    video.write_video(tmp_path / "b.gif", frames, dt=0.008)  # hopper's 8 ms: every 3rd frame
    assert iio.imread(tmp_path / "b.gif", index=None).shape[0] == 4
    assert iio.immeta(tmp_path / "b.gif", index=0)["duration"] == 20
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif", "b.gif"]  # no temporary files left


def test_no_renderer_is_one_line_exit_3_before_compiling(run_dir, tmp_path, capsys, monkeypatch):
    import mujoco

    def no_gl(*args, **kwargs):
        raise mujoco.FatalError("an OpenGL platform library has not been loaded into this process")

    monkeypatch.setattr(mujoco, "Renderer", no_gl)
    copy = _copy_run(run_dir, tmp_path / "run")
    assert evaluate.main([str(copy), "--video", str(tmp_path / "v.mp4")]) == NO_RENDERER
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "cannot render" in lines[0] and "MUJOCO_GL" in lines[0], err
    assert not (copy / "eval.json").exists() and not (tmp_path / "v.mp4").exists()


def test_unusable_mujoco_gl_is_one_line_exit_3(run_dir, tmp_path):
    # MuJoCo sets up MUJOCO_GL's backend at import: a bad name (or osmesa without
    # libosmesa6) fails there, before anything of the run is loaded.
    env = dict(os.environ, MUJOCO_GL="no_such_backend")
    result = subprocess.run([sys.executable, "-m", "stac_brax.evaluate", str(run_dir), "--video",
                             str(tmp_path / "v.mp4")], capture_output=True, text=True, timeout=300,
                            cwd=tmp_path, env=env)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == NO_RENDERER, result.stderr
    assert len(lines) == 1 and "MUJOCO_GL=no_such_backend" in lines[0], result.stderr
    assert not (tmp_path / "v.mp4").exists()


# -- bad input ---------------------------------------------------------------------

def _make_case(case, run_dir, tmp_path):
    target = tmp_path / "run"
    if case == "missing":
        return target
    target.mkdir()
    if case == "empty":
        return target
    config = json.loads((run_dir / "config.json").read_text())
    if case == "bad_json":
        (target / "config.json").write_text("{not json")
        return target
    if case == "other_size":
        config["hidden"] = [8, 8]
    (target / "config.json").write_text(json.dumps(config))
    checkpoint = (run_dir / "checkpoint.msgpack").read_bytes()
    if case == "garbage_checkpoint":
        (target / "checkpoint.msgpack").write_bytes(os.urandom(2000))
    elif case == "truncated_checkpoint":
        (target / "checkpoint.msgpack").write_bytes(checkpoint[: len(checkpoint) // 3])
    elif case in ("other_size", "good"):
        (target / "checkpoint.msgpack").write_bytes(checkpoint)
    return target


@pytest.mark.parametrize(
    "case, extra, message",
    [
        ("missing", [], "is not a directory"),
        ("empty", [], "is not a run directory: it has no config.json"),
        ("bad_json", [], "config.json is not a"),
        ("no_checkpoint", [], "has no checkpoint.msgpack"),
        ("garbage_checkpoint", [], "cannot be restored"),
        ("truncated_checkpoint", [], "cannot be restored"),
        ("other_size", [], "does not match its config.json"),
        ("good", ["--episodes", "0"], "--episodes: must be a positive integer"),
        ("good", ["--episodes", "two"], "--episodes: must be a positive integer"),
        ("good", ["--deterministic", "--dropout-on"], "not allowed with"),
        ("good", ["--video", "{tmp}/clip.avi"], "--video must end in .mp4 or .gif"),
        ("good", ["--video", "{tmp}/no_dir/clip.mp4"], "is not a writable directory"),
        ("good", ["--width", "321"], "must be even"),
    ],
)
def test_bad_input_is_one_line_exit_2_no_traceback(case, extra, message, run_dir, tmp_path, capsys):
    target = _make_case(case, run_dir, tmp_path)
    code = evaluate.main([str(target), *[a.format(tmp=tmp_path) for a in extra]])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, err
    assert len(lines) == 1 and message in lines[0], err
    assert "Traceback" not in err
    assert not (target / "eval.json").exists()
