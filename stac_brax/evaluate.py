"""Look at a trained agent: evaluate a run's checkpoint, render an episode, plot its critic.

    python -m stac_brax.evaluate RUN_DIR [--episodes N] [--deterministic | --dropout-on]
                                 [--seed K] [--video out.mp4|out.gif] [--plot]

Loads ``RUN_DIR/config.json`` and ``RUN_DIR/checkpoint.msgpack``, runs N
evaluation episodes as one compiled batch (the same rollout and metrics as
training's evaluation, :mod:`stac_brax.eval_rollouts`), prints the return's mean
+- std and the critic's value-estimation error, and writes ``RUN_DIR/eval.json``.

- ``--video``: replays episode 0's physics states (qpos/qvel of the MJX
  pipeline state) in the env's MuJoCo C model and renders them with MuJoCo's
  offscreen renderer, one frame per env step at 1/dt frames per second.
- ``--plot``: ``RUN_DIR/eval_episode.png`` with episode 0's reward, the critic's
  mu(s_t, a_t) with a +-sigma band and the realised soft return G_t (Figure 6's
  overestimation, step by step), and the same series in ``eval_episode.csv``.

Exit codes: 0 done; 2 bad input (not a run directory, missing or corrupt
checkpoint, bad flag), one line on stderr; 3 MuJoCo's OpenGL backend cannot be
set up (for ``--video``, or a ``MUJOCO_GL`` naming a missing or unknown
backend), one line, before anything is compiled or written.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import os
import sys
from pathlib import Path
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from stac_brax import compile_cache, run_io
from stac_brax.cli import OneLineParser
from stac_brax.cli import one_line as _one_line
from stac_brax.video import (VIDEO_SUFFIXES, RenderUnavailable, VideoError, default_gl_backend, gif_stride,
                             no_backend_message, open_renderer, render_frames, resolve_camera, write_video)
from stac_brax.config import Config, ConfigError
from stac_brax.eval_rollouts import (
    Trajectory,
    discounted_soft_returns,
    episode_stats,
    make_rollout,
    summarize_episodes,
)



class EvaluateError(ValueError):
    """Bad input; its message is one line (exit code 2)."""


# -- loading a run ---------------------------------------------------------------

class LoadedRun(NamedTuple):
    cfg: Config  # the run's config with this evaluation's episodes and mode
    env: object
    agent: object
    train: object  # the restored TrainState


def load_run(run_dir: Path, episodes: Optional[int] = None, deterministic: bool = True) -> LoadedRun:
    """Restores a run's env, agent and final TrainState; raises EvaluateError (one line).

    ``episodes`` defaults to the run's own ``eval_episodes``. ``deterministic``
    is the mean action with dropout off, else sampled actions with dropout on.
    """
    try:
        # MuJoCo picks its GL backend at import: after main() chose it, before anything else.
        import mujoco  # noqa: F401

        from stac_brax import runner
    except Exception as err:
        # MuJoCo sets up the backend named by MUJOCO_GL at import, and a missing
        # library (e.g. osmesa without libosmesa6) or a bad name fails right there.
        if not os.environ.get("MUJOCO_GL"):
            raise
        raise RenderUnavailable(no_backend_message(err)) from None

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise EvaluateError(f"{run_dir} is not a directory")
    if not (run_dir / "config.json").is_file():
        raise EvaluateError(f"{run_dir} is not a run directory: it has no config.json")
    try:
        cfg = run_io.load_config(run_dir)
    except ConfigError as err:  # its message names the file
        raise EvaluateError(_one_line(err)) from None
    except (OSError, ValueError, TypeError) as err:  # JSONDecodeError is a ValueError
        raise EvaluateError(f"{run_dir / 'config.json'} is not a valid run config: {_one_line(err)}") from None
    checkpoint = run_dir / "checkpoint.msgpack"
    if not checkpoint.is_file():
        raise EvaluateError(f"{run_dir} has no checkpoint.msgpack (a run writes it when it finishes)")

    # Neither the replay buffer nor the training envs exist here; shrinking them
    # keeps prepare()'s free-memory check from refusing a big run on a small machine.
    # Evaluation reads no beta: a learned one (--beta auto or bandit), which needs a buffer, is set aside.
    cfg = dataclasses.replace(cfg.with_fixed_beta(), eval_episodes=cfg.eval_episodes if episodes is None else episodes,
                              eval_deterministic=deterministic, buffer_size=1, num_envs=1)
    try:
        cfg, _, agent, env = runner.prepare(cfg)  # evaluation envs, separate from training envs
    except ConfigError as err:
        raise EvaluateError(f"cannot evaluate {run_dir}: {_one_line(err)}") from None
    template = agent.init(jax.random.key(0))
    try:
        train = run_io.load_checkpoint(checkpoint, template)
    except Exception as err:  # msgpack and flax raise many types for a damaged file
        raise EvaluateError(f"{checkpoint} cannot be restored: {_one_line(err)}") from None
    _check_matches(train, template, checkpoint)
    return LoadedRun(cfg, env, agent, train)


def _check_matches(restored, template, path: Path) -> None:
    """Flax restores whatever arrays the file holds; a checkpoint of another
    network size would only fail deep inside the first forward pass."""
    got = jax.tree_util.tree_leaves(restored)
    want = jax.tree_util.tree_leaves(template)
    if len(got) != len(want) or any(np.shape(g) != np.shape(w) for g, w in zip(got, want)):
        raise EvaluateError(f"{path} does not match its config.json (other network sizes or env)")


# -- the evaluation batch ----------------------------------------------------------

class Evaluation(NamedTuple):
    """N episodes of one compiled batch, as NumPy arrays (T = episode_length).

    traj: Trajectory with (T, N) fields and qpos/qvel (T, N, nq)/(T, N, nv).
    returns: (T, N) realised soft returns G_t (zero after each episode's end).
    stats: per-episode ``return``, ``length``, ``value_error``, ``value_error_start``, each (N,).
    metrics: the training run's EVAL_METRICS over these episodes (floats).
    alpha, gamma: the temperature and discount the soft returns used.
    """

    traj: Trajectory
    returns: np.ndarray
    stats: dict
    metrics: dict
    alpha: float
    gamma: float


def make_evaluation_program(cfg: Config, env, agent):
    """``program(train, key, hparams) -> (Trajectory, G, stats, metrics)``, to jit once.

    The rollout and metrics are training's own (``make_evaluate``), with the
    physics states kept for rendering.
    """
    rollout = make_rollout(env, agent, cfg.eval_episodes, cfg.episode_length, cfg.eval_deterministic,
                           record_physics=True)

    def program(train, key, hparams):
        traj = rollout(train, key)
        returns = discounted_soft_returns(traj.reward, traj.log_prob, traj.alive, hparams.gamma,
                                          jnp.exp(train.log_alpha))
        stats = episode_stats(traj, returns)
        return traj, returns, stats, summarize_episodes(stats)

    return program


def evaluate_run(run: LoadedRun, seed: int) -> Evaluation:
    """Runs ``run.cfg.eval_episodes`` episodes from ``jax.random.key(seed)``."""
    program = jax.jit(make_evaluation_program(run.cfg, run.env, run.agent))
    out = jax.device_get(program(run.train, jax.random.key(seed), run.agent.hparams))
    traj, returns, stats, metrics = out
    traj = Trajectory(*(None if x is None else np.asarray(x) for x in traj))
    return Evaluation(
        traj=traj,
        returns=np.asarray(returns),
        stats={k: np.asarray(v) for k, v in stats.items()},
        metrics={k: float(v) for k, v in metrics.items()},
        alpha=float(np.exp(run.train.log_alpha)),
        gamma=float(run.cfg.gamma),
    )


def eval_record(run: LoadedRun, ev: Evaluation, seed: int) -> dict:
    """The content of eval.json: EVAL_METRICS plus per-episode numbers and settings."""
    return {
        **ev.metrics,
        "env": run.cfg.env,
        "episodes": run.cfg.eval_episodes,
        "mode": "deterministic" if run.cfg.eval_deterministic else "dropout-on",
        "seed": seed,
        "checkpoint_updates": int(run.train.num_updates),
        "alpha": ev.alpha,
        "gamma": ev.gamma,
        "episode_returns": ev.stats["return"].tolist(),
        "episode_lengths": ev.stats["length"].astype(int).tolist(),
        "episode_value_errors": ev.stats["value_error"].tolist(),
        "video": None,
        "plot": None,
    }


def episode_series(ev: Evaluation, index: int = 0) -> dict:
    """Episode ``index``'s per-step series, each (L,) with L its length:
    ``t``, ``reward``, ``mu``, ``sigma``, ``soft_return`` (G_t), ``log_prob``."""
    length = int(ev.stats["length"][index])
    traj = ev.traj
    return {
        "t": np.arange(length),
        "reward": traj.reward[:length, index],
        "mu": traj.mu[:length, index],
        "sigma": traj.sigma[:length, index],
        "soft_return": ev.returns[:length, index],
        "log_prob": traj.log_prob[:length, index],
    }


# -- plot --------------------------------------------------------------------------

def episode_figure(series: dict, title: str, cut_at_time_limit: bool = False, gamma: float = 0.99):
    """Figure: top, mu(s_t, a_t) with a +-sigma band and the realised soft return
    G_t; bottom, the reward r_t. ``cut_at_time_limit`` shades the last
    1/(1-gamma) steps, where G_t lacks the bootstrap a time limit cuts off."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, mu, sigma = series["t"], series["mu"], series["sigma"]
    fig, (ax_v, ax_r) = plt.subplots(2, 1, sharex=True, figsize=(8, 6), gridspec_kw={"height_ratios": [3, 1]})
    ax_v.plot(t, mu, color="C0", label="critic mu(s_t, a_t)")
    ax_v.fill_between(t, mu - sigma, mu + sigma, color="C0", alpha=0.25, label="mu +- sigma")
    ax_v.plot(t, series["soft_return"], color="C3", label="realised soft return G_t")
    if cut_at_time_limit and len(t):
        horizon_steps = 1.0 / (1.0 - gamma)
        for ax in (ax_v, ax_r):
            ax.axvspan(max(t[-1] - horizon_steps, 0), t[-1], color="0.85", zorder=0)
        ax_v.plot([], [], color="0.85", linewidth=8, label="G_t cut by the time limit")
    ax_v.set_ylabel("soft Q-value")
    ax_v.set_title(title)
    ax_v.legend(loc="best", fontsize="small")
    ax_v.grid(alpha=0.3)
    ax_r.plot(t, series["reward"], color="C2", label="reward r_t")
    ax_r.set_xlabel("env step t")
    ax_r.set_ylabel("reward")
    ax_r.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def write_episode_plot(series: dict, path: Path, title: str, cut_at_time_limit: bool, gamma: float) -> None:
    import matplotlib.pyplot as plt

    fig = episode_figure(series, title, cut_at_time_limit, gamma)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    run_io.atomic_write_bytes(path, buf.getvalue())


def write_series_csv(series: dict, path: Path) -> None:
    """One row per step, columns in ``series`` order (the data behind the plot)."""
    columns = list(series)
    rows = zip(*(series[c].tolist() for c in columns))
    text = ",".join(columns) + "\n" + "".join(",".join(repr(v) for v in row) + "\n" for row in rows)
    run_io.atomic_write_text(path, text)


# -- command line ------------------------------------------------------------------

def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got '{text}'")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got '{text}'")
    return value


def _even_size(text: str) -> int:
    value = _positive_int(text)
    if value % 2:
        raise argparse.ArgumentTypeError(f"must be even (H.264 video), got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="python -m stac_brax.evaluate",
        description="Evaluate a run's checkpoint; optionally render an episode and plot the critic along it.",
    )
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run directory written by train.py")
    parser.add_argument("--episodes", type=_positive_int, default=None,
                        help="episodes, run as one compiled batch (default: the run's eval_episodes)")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--deterministic", dest="deterministic", action="store_true", default=True,
                      help="mean action, dropout off (default)")
    mode.add_argument("--dropout-on", dest="deterministic", action="store_false",
                      help="sampled actions with Monte-Carlo dropout on in the policy")
    parser.add_argument("--seed", type=_seed, default=None, help="evaluation seed (default: the run's seed)")
    parser.add_argument("--video", type=Path, default=None, metavar="OUT.mp4|OUT.gif",
                        help="render episode 0 to this file (MuJoCo offscreen; MUJOCO_GL defaults to egl)")
    parser.add_argument("--width", type=_even_size, default=320, help="video width in pixels")
    parser.add_argument("--height", type=_even_size, default=240, help="video height in pixels")
    parser.add_argument("--camera", default=None,
                        help="camera name or index (default: 'track' if the model has it, else the free camera)")
    parser.add_argument("--plot", action="store_true",
                        help="write RUN_DIR/eval_episode.png and .csv: reward, mu +- sigma and G_t of episode 0")
    return parser


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exit_:  # argparse has printed its one line
        return int(exit_.code or 0)
    compile_cache.enable()
    try:
        return _run(args)
    except (EvaluateError, VideoError) as err:
        print(f"evaluate: error: {err}", file=sys.stderr)
        return 2
    except RenderUnavailable as err:
        print(f"evaluate: {err}", file=sys.stderr)
        return 3
    except OSError as err:  # a write that failed midway (a full disk): the run directory itself is untouched
        print(f"evaluate: error: cannot write {err.filename or 'an output file'}: {run_io.os_reason(err)}; "
              "the run directory's own files are unchanged; fix it and run the command again", file=sys.stderr)
        return 1


def _run(args) -> int:
    run_dir: Path = args.run_dir
    if args.video is not None:
        _check_video_path(args.video)
        default_gl_backend()
    if run_dir.is_dir():
        try:
            run_io.probe_writable(run_dir, f"{run_dir} is not writable (eval.json goes there)")
        except ConfigError as err:
            raise EvaluateError(str(err)) from None
    run = load_run(run_dir, args.episodes, args.deterministic)
    seed = run.cfg.seed if args.seed is None else args.seed
    from stac_brax import envs  # imports mujoco: only after the MUJOCO_GL checks above

    if args.video is not None and envs.is_host_env(run.cfg.env):
        raise EvaluateError(f"--video replays MJX physics states; {run.cfg.env} is stepped on the host "
                            f"(Gymnasium), so evaluate it without --video")

    renderer = camera = None
    if args.video is not None:  # before compiling, so a machine without OpenGL costs seconds
        mj_model = run.env.sys.mj_model
        camera = resolve_camera(mj_model, args.camera)
        renderer = open_renderer(mj_model, args.width, args.height)
    try:
        ev = evaluate_run(run, seed)
        length0 = int(ev.stats["length"][0])
        frames = None if renderer is None else render_frames(
            renderer, run.env.sys.mj_model, ev.traj.qpos[:length0, 0], ev.traj.qvel[:length0, 0], camera)
    finally:
        if renderer is not None:
            renderer.close()

    record = eval_record(run, ev, seed)
    m = ev.metrics
    mode = record["mode"]
    print(f"{run.cfg.env}: {run.cfg.eval_episodes} episodes ({mode}, seed {seed}): "
          f"return {m['eval_return']:.2f} +- {m['eval_return_std']:.2f}, length {m['eval_length']:.1f}")
    print(f"value-estimation error (critic mu - realised soft return): {m['value_error']:+.3f} "
          f"over the episodes' steps, {m['value_error_start']:+.3f} at t=0")
    if frames is not None:
        dt = float(run.env.dt)
        write_video(args.video, frames, dt)
        record["video"] = str(args.video)
        shown = len(frames[::gif_stride(dt)]) if args.video.suffix.lower() == ".gif" else len(frames)
        print(f"video: {args.video} ({shown} frames of {args.width}x{args.height}, episode 0, "
              f"{length0 * dt:.2f} s)")
    if args.plot:
        series = episode_series(ev, 0)
        title = (f"{run.cfg.env}, episode 0 ({mode}): return {ev.stats['return'][0]:.1f}, "
                 f"value error (mean mu - G) {ev.stats['value_error'][0]:+.2f}")
        cut = length0 >= run.cfg.episode_length
        write_episode_plot(series, run_dir / "eval_episode.png", title, cut, ev.gamma)
        write_series_csv(series, run_dir / "eval_episode.csv")
        record["plot"] = str(run_dir / "eval_episode.png")
        print(f"plot: {run_dir / 'eval_episode.png'} (data: eval_episode.csv)")
    run_io.write_json(run_dir / "eval.json", record)
    print(f"wrote {run_dir / 'eval.json'}")
    return 0


def _check_video_path(path: Path) -> None:
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise EvaluateError(f"--video must end in {' or '.join(VIDEO_SUFFIXES)}, got '{path.name}'")
    parent = path.parent
    if not parent.is_dir():
        raise EvaluateError(f"--video {path}: {parent} is not a writable directory")
    try:
        run_io.probe_writable(parent, f"--video {path}: {parent} is not a writable directory")
    except ConfigError as err:
        raise EvaluateError(str(err)) from None


if __name__ == "__main__":
    sys.exit(main())
