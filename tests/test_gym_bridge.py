"""The Gymnasium bridge: exact transitions against a plain Gymnasium loop, the
episode bookkeeping, action rescaling, errors, vmap, and a training run."""

import dataclasses
import shutil

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium import spaces

from stac_brax.envs import gym_bridge
from stac_brax import evaluate, run_io, run_state, runner
from stac_brax.config import Config
from stac_brax.eval_rollouts import make_evaluate
from tests.conftest import snapshot_checkpoint, without_timings

PROBE_ID = "GymBridgeProbe-v0"


class ProbeEnv(gym.Env):
    """obs = [t, kind, last action...]; kind = seed % 2; kind 0 terminates at t = 3."""

    action_space = spaces.Box(np.array([-2.0, 0.0], np.float32), np.array([2.0, 10.0], np.float32))
    observation_space = spaces.Box(-np.inf, np.inf, (4,), np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.kind = 0, seed % 2
        return self._obs(np.zeros(2)), {}

    def step(self, action):
        self.t += 1
        terminated = self.kind == 0 and self.t == 3
        return self._obs(action), float(self.t), terminated, False, {}

    def _obs(self, action):
        return np.array([self.t, self.kind, *action], np.float64)


if PROBE_ID not in gym.envs.registry:
    gym.register(id=PROBE_ID, entry_point=ProbeEnv)


def _bridge_rollout(env, key, actions):
    """Jitted reset + scan of batch_step (inside a lax.cond) over actions (T, B, A)."""

    def run(key, actions):
        state = env.batch_reset(jax.random.split(key, actions.shape[1]))

        def body(state, action):
            new = jax.lax.cond(state.info["steps"][0] >= 0, env.batch_step, lambda s, a: s, state, action)
            info = new.info
            return new, dict(obs=state.obs, reward=new.reward, terminated=info["terminated"],
                             truncated=info["truncated"], next_obs=info["next_obs"], new_obs=new.obs,
                             done=new.done, last_length=info["last_length"], last_return=info["last_return"])

        return jax.lax.scan(body, state, actions)[1]

    return jax.device_get(jax.jit(run)(key, actions))


def _plain_rollout(gym_id, episode_length, key, actions):
    """The same episodes in a plain Python loop over Gymnasium envs (their own TimeLimit)."""
    steps, num_envs = actions.shape[:2]
    _, seeds = jax.jit(gym_bridge.reset_seeds)(jax.random.split(key, num_envs))
    seeds, episodes = [int(s) for s in np.asarray(seeds)], [0] * num_envs
    envs = [gym.make(gym_id, max_episode_steps=episode_length) for _ in range(num_envs)]
    obs = [env.reset(seed=s)[0] for env, s in zip(envs, seeds)]
    out = {k: np.zeros((steps, num_envs) + shape, np.float32) for k, shape in
           [("obs", obs[0].shape), ("reward", ()), ("terminated", ()), ("truncated", ()), ("next_obs", obs[0].shape),
            ("new_obs", obs[0].shape)]}
    for t in range(steps):
        for i, env in enumerate(envs):
            out["obs"][t, i] = obs[i]
            o, r, term, trunc, _ = env.step(gym_bridge.rescale_action(env.action_space, actions[t, i]))
            out["reward"][t, i], out["terminated"][t, i], out["next_obs"][t, i] = r, term, o
            out["truncated"][t, i] = trunc and not term
            if term or trunc:
                episodes[i] += 1
                o, _ = env.reset(seed=gym_bridge.episode_seed(seeds[i], episodes[i]))
            obs[i] = out["new_obs"][t, i] = o
    return out


@pytest.mark.parametrize("gym_id", ["BipedalWalker-v3", "Hopper-v4"])
def test_same_transitions_as_a_plain_gymnasium_loop(gym_id):
    episode_length, steps, num_envs = 25, 60, 2
    env = gym_bridge.make(gym_id, episode_length=episode_length)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, num_envs, env.action_size)).astype(np.float32)
    key = jax.random.key(3)
    got = _bridge_rollout(env, key, actions)
    want = _plain_rollout(gym_id, episode_length, key, actions)
    for name in want:
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)
    assert got["obs"].dtype == np.float32
    assert got["done"].sum() >= 2 * num_envs  # auto-resets happened (every 25 steps at the latest)
    # A second run from the same key repeats the episodes exactly (seeded resets).
    again = _bridge_rollout(env, key, actions)
    for name in want:
        np.testing.assert_array_equal(again[name], got[name], err_msg=name)


def test_termination_and_truncation_kept_apart():
    env = gym_bridge.make(PROBE_ID, episode_length=5)
    actions = np.zeros((20, 6, 2), np.float32)
    got = _bridge_rollout(env, jax.random.key(0), actions)
    term, trunc, done = got["terminated"], got["truncated"], got["done"]
    assert term.sum() > 0 and trunc.sum() > 0
    assert not np.any((term > 0) & (trunc > 0))
    np.testing.assert_array_equal(done, np.maximum(term, trunc))
    kind = got["next_obs"][..., 1]
    t_end = got["next_obs"][..., 0]
    np.testing.assert_array_equal(t_end[term > 0], 3)  # kind 0 terminates at t = 3
    np.testing.assert_array_equal(kind[term > 0], 0)
    np.testing.assert_array_equal(t_end[trunc > 0], 5)  # the time limit is truncation
    np.testing.assert_array_equal(kind[trunc > 0], 1)
    np.testing.assert_array_equal(got["new_obs"][..., 0][done > 0], 0)  # obs is the fresh episode's first
    np.testing.assert_array_equal(got["last_length"][done > 0], t_end[done > 0])
    np.testing.assert_allclose(got["last_return"][done > 0], (t_end * (t_end + 1) / 2)[done > 0])
    # Not-done steps: obs advances by one, next_obs is the new obs.
    live = done == 0
    np.testing.assert_array_equal(got["new_obs"][live], got["next_obs"][live])
    # Both kinds occur, so seeds really differ per reset.
    assert set(np.unique(got["new_obs"][..., 1])) == {0.0, 1.0}


def test_episode_seeds_differ_per_episode_and_env_and_repeat():
    first = [gym_bridge.episode_seed(7, k) for k in range(50)]
    assert first[0] == 7 and len(set(first)) == 50
    assert first == [gym_bridge.episode_seed(7, k) for k in range(50)]
    assert gym_bridge.episode_seed(8, 1) != gym_bridge.episode_seed(7, 1)
    assert all(0 <= s < 2**32 for s in first)


def test_actions_rescaled_to_box_bounds():
    env = gym_bridge.make(PROBE_ID, episode_length=50)
    actions = np.array([[[-1, -1], [1, 1], [0, 0], [1.5, -3], [0.5, -0.5]]], np.float32)  # T=1, B=5
    got = _bridge_rollout(env, jax.random.key(0), actions)
    np.testing.assert_allclose(got["next_obs"][0, :, 2:], [[-2, 0], [2, 10], [0, 5], [2, 0], [1, 2.5]], rtol=1e-6)


def test_one_line_errors():
    with pytest.raises(ValueError, match="Discrete action space") as err:
        gym_bridge.make("CartPole-v1")
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="unknown Gymnasium env 'NoSuchEnv-v9'") as err:
        gym_bridge.make("NoSuchEnv-v9")
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="episode_length"):
        gym_bridge.make(PROBE_ID, episode_length=0)
    assert gym_bridge.is_gym_id("BipedalWalker-v3") and gym_bridge.is_gym_id("Humanoid-v4")
    assert not gym_bridge.is_gym_id("halfcheetah")


def test_stale_state_refused_and_shapes_without_running():
    env = gym_bridge.make(PROBE_ID, episode_length=5)
    shape = jax.eval_shape(env.reset, jax.random.key(0))  # what runner.check_memory does
    assert shape.obs.shape == (4,) and shape.info["next_obs"].shape == (4,)
    assert not env._pools  # eval_shape ran no callback
    step = jax.jit(env.batch_step)
    state = jax.jit(env.batch_reset)(jax.random.split(jax.random.key(0), 2))
    step(state, jnp.zeros((2, 2))).obs.block_until_ready()
    with pytest.raises(Exception, match="cannot be rewound"):
        step(state, jnp.zeros((2, 2))).obs.block_until_ready()


def test_vmap_over_seeds_needs_the_pure_callback():
    actions = np.random.default_rng(1).uniform(-1, 1, (12, 3, 2)).astype(np.float32)
    keys = jax.random.split(jax.random.key(5), 2)
    io_env = gym_bridge.make(PROBE_ID, episode_length=5)
    assert not io_env.supports_vmap
    with pytest.raises(ValueError, match="vmap"):
        jax.jit(jax.vmap(io_env.batch_reset))(jax.vmap(lambda k: jax.random.split(k, 3))(keys))
    pure_env = gym_bridge.make(PROBE_ID, episode_length=5, callback="pure")
    assert pure_env.supports_vmap

    def run(key):
        state = pure_env.batch_reset(jax.random.split(key, 3))
        return jax.lax.scan(lambda s, a: (pure_env.batch_step(s, a),) * 2, state, actions)[1]

    batched = jax.device_get(jax.jit(jax.vmap(run))(keys))
    assert list(pure_env._pools) == [(2, 3)]  # one host call steps all 2 x 3 envs
    for seed in range(2):  # each seed's slice is that seed's own unvmapped run
        single = _bridge_rollout(io_env, keys[seed], actions)
        np.testing.assert_array_equal(batched.info["next_obs"][seed], single["next_obs"])
        np.testing.assert_array_equal(batched.obs[seed], single["new_obs"])


@pytest.mark.slow  # minutes of training on 2 cores: `pytest -m slow`
def test_bipedal_walker_trains_end_to_end(tmp_path):
    cfg = Config(env="BipedalWalker-v3", hidden=(32, 32), total_steps=1500, start_steps=500, num_envs=2,
                 eval_every=500, eval_episodes=2, episode_length=200, batch_size=64, chunk_steps=200,
                 buffer_size=2000)
    setup = runner.prepare(cfg)  # envs.make routes the plain Gymnasium id to the bridge
    assert isinstance(setup.env, gym_bridge.GymBridge) and setup.eval_env is not setup.env
    cfg = setup.cfg
    compiled = runner.compile_run(setup)
    first = runner.train(cfg, out=str(tmp_path / "run"), progress=False, setup=setup, compiled=compiled)
    assert [r["env_steps"] for r in first.rows] == [600, 1000, 1500]  # evals at chunk ends (200)
    for name in ("metrics.csv", "summary.json", "checkpoint.msgpack"):
        assert (first.run_dir / name).is_file()
    assert all(np.isfinite(list(r.values())).all() for r in first.rows)
    assert first.summary["updates"] == 1500 - 500 + 2
    assert sum(r["episodes"] for r in first.rows) > 0
    # Same seed, same envs and compiled programs: the same metrics (seeded resets).
    second = runner.train(dataclasses.replace(cfg, seed=0), progress=False, setup=setup, compiled=compiled,
                          write=False)
    strip = [{k: v for k, v in r.items() if not k.endswith("_seconds")} for r in first.rows]
    assert strip == [{k: v for k, v in r.items() if not k.endswith("_seconds")} for r in second.rows]

    # --resume: the checkpoint at 1000 transitions continues with new episodes (host envs
    # cannot be put back mid-episode), the same ones on every resume of that checkpoint.
    snapshot = tmp_path / "at1000"
    with snapshot_checkpoint(1000, snapshot):
        runner.train(cfg, out=str(tmp_path / "full"), progress=False, setup=setup, compiled=compiled)
    stored, _ = run_state.load_run_state(snapshot / run_io.RESUME_FILE, first.loop_state)
    copy = tmp_path / "at1000_again"
    shutil.copytree(snapshot, copy)
    resumed = runner.train(cfg, progress=False, setup=setup, compiled=compiled, resume=str(snapshot))
    again = runner.train(cfg, progress=False, setup=setup, compiled=compiled, resume=str(copy))
    assert [r["env_steps"] for r in resumed.rows] == [600, 1000, 1500]
    assert without_timings(resumed.rows[:2]) == without_timings(first.rows[:2])  # up to the checkpoint
    assert without_timings(resumed.rows) == without_timings(again.rows)
    assert resumed.summary["updates"] == first.summary["updates"]
    # The buffer's first 1000 rows are the checkpoint's; the 500 after it come from new episodes.
    np.testing.assert_array_equal(np.asarray(resumed.loop_state.buffer.data.obs[:1000]),
                                  np.asarray(stored.buffer.data.obs[:1000]))
    after = np.asarray(resumed.loop_state.buffer.data.obs[1000:1002])
    assert not np.array_equal(after, np.asarray(first.loop_state.buffer.data.obs[1000:1002]))
    assert int(resumed.loop_state.buffer.size) == 1500


@pytest.mark.slow  # minutes of training on 2 cores: `pytest -m slow`
def test_mujoco_envs_resume_exactly_mid_episode(tmp_path, capsys):
    # A MuJoCo env's checkpoint carries its envs (their whole MjData, step counts and
    # seeds), so a resumed run is the uninterrupted run: every row and the buffer.
    cfg = Config(env="gym:Hopper-v4", hidden=(32, 32), total_steps=1500, start_steps=500, num_envs=2,
                 eval_every=500, eval_episodes=2, episode_length=200, batch_size=64, chunk_steps=250,
                 buffer_size=2000, checkpoint_every=500)
    setup = runner.prepare(cfg)
    cfg = setup.cfg
    compiled = runner.compile_run(setup)
    snapshot = tmp_path / "at1000"
    with snapshot_checkpoint(1000, snapshot):
        full = runner.train(cfg, out=str(tmp_path / "full"), progress=False, setup=setup, compiled=compiled)
    stored = run_state.read_run_state(snapshot / run_io.RESUME_FILE)
    assert stored["progress"]["env_steps"] == 1000 and stored["host_envs"] is not None
    steps = np.asarray(run_state.restore_run_state(stored, full.loop_state)[0].env_state.info["steps"])
    assert steps.max() > 0  # the checkpoint cut episodes mid-way: what the resume must continue
    resumed = runner.train(cfg, progress=False, setup=setup, compiled=compiled, resume=str(snapshot))
    assert [r["env_steps"] for r in resumed.rows] == [500, 1000, 1500]
    assert without_timings(resumed.rows) == without_timings(full.rows)
    for name in ("obs", "reward", "terminated", "truncated"):
        np.testing.assert_array_equal(np.asarray(getattr(resumed.loop_state.buffer.data, name)),
                                      np.asarray(getattr(full.loop_state.buffer.data, name)))

    # The finished run is one `python -m stac_brax.evaluate` reads: the bridge has no MJX
    # physics states to record, and the evaluation is training's own.
    loaded = evaluate.load_run(tmp_path / "full", 2, deterministic=True)
    ev = evaluate.evaluate_run(loaded, seed=cfg.seed)
    assert ev.traj.qpos is None
    train_eval = jax.jit(make_evaluate(loaded.cfg, loaded.env, loaded.agent))
    expected = jax.device_get(train_eval(loaded.train, jax.random.key(cfg.seed), loaded.agent.hparams))
    for name, value in expected.items():
        assert ev.metrics[name] == pytest.approx(float(value), rel=1e-6, abs=1e-6), name
    # No physics states to replay: --video is refused in one line, before anything compiles.
    assert evaluate.main([str(tmp_path / "full"), "--video", str(tmp_path / "clip.mp4")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "stepped on the host" in err


def test_host_state_only_for_mujoco_pools_at_the_given_obs():
    bridge = gym_bridge.make("Hopper-v4", episode_length=50)
    state = bridge.batch_reset(jax.random.split(jax.random.key(0), 2))
    state = bridge.batch_step(state, jnp.full((2, 3), 0.3))
    blob = bridge.host_state(state.obs)
    assert blob is not None
    assert bridge.host_state(state.obs + 1.0) is None  # not the pool's current obs
    assert bridge.host_state(state.obs[:1]) is None  # no pool of that batch shape
    after = bridge.batch_step(state, jnp.full((2, 3), -0.2))
    # Another bridge's fresh pool, put back where the first one was: the same next step.
    other = gym_bridge.make("Hopper-v4", episode_length=50)
    other.batch_reset(jax.random.split(jax.random.key(5), 2))
    other.restore_host_state(blob)
    again = other.batch_step(state, jnp.full((2, 3), -0.2))
    np.testing.assert_array_equal(np.asarray(again.obs), np.asarray(after.obs))
    np.testing.assert_array_equal(np.asarray(again.reward), np.asarray(after.reward))
    with pytest.raises(ValueError, match="host envs"):
        gym_bridge.make("Walker2d-v4").restore_host_state(blob)
    probe = gym_bridge.make(PROBE_ID, episode_length=10)
    probe_state = probe.batch_reset(jax.random.split(jax.random.key(0), 2))
    assert probe.host_state(probe_state.obs) is None  # not a MuJoCo env: resumes with new episodes
