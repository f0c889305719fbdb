"""Adaptive beta: the window read back from the ring buffer, soft returns-to-go over
finished episodes (against a plain NumPy loop), the bias measurement, ACC's
controller step, the schedule, and jit / lax.scan use. Tiny shapes: seconds."""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stac_brax import adaptive_beta as ab
from stac_brax import loop, replay_buffer
from stac_brax.replay_buffer import Transition

GAMMA, ALPHA = 0.9, 0.3


class FakeTrain(NamedTuple):
    log_alpha: jax.Array


class FakeHparams(NamedTuple):
    gamma: jax.Array


TRAIN = FakeTrain(jnp.log(jnp.float32(ALPHA)))
HP = FakeHparams(jnp.float32(GAMMA))


# A fake agent: closed-form functions of (obs, action) so NumPy can recompute them.
def _mu(obs, action):
    return 0.1 * obs[:, 0] + 0.3 * obs[:, 1] + 0.5 * action[:, 0]


def _policy_log_prob(obs, action):
    return -0.2 * obs[:, 1] + 0.05 * action[:, 0] - 0.1


def _act(obs):
    return jnp.cos(obs[:, :1])


class FakeAgent(NamedTuple):
    act: object
    critic_value: object
    log_prob: object
    sample: object


AGENT = FakeAgent(
    act=lambda train, obs, key, deterministic=False, hparams=None: _act(obs),
    critic_value=lambda train, obs, action: (_mu(obs, action), jnp.ones(obs.shape[0])),
    log_prob=lambda train, obs, action: _policy_log_prob(obs, action),
    sample=lambda train, obs, key, hparams=None: (_act(obs), _policy_log_prob(obs, _act(obs))),
)


def _np_soft_value(next_obs):
    """V(s') of the fake agent, in NumPy (float64)."""
    a = np.cos(next_obs[:, :1])
    mu = 0.1 * next_obs[:, 0] + 0.3 * next_obs[:, 1] + 0.5 * a[:, 0]
    return mu - ALPHA * (-0.2 * next_obs[:, 1] + 0.05 * a[:, 0] - 0.1)


class Stream(NamedTuple):
    """Everything inserted, time-major (S vector steps, n envs)."""

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    log_prob: np.ndarray


def _stream(num_steps, num_envs, terminated, truncated, seed=0):
    rng = np.random.default_rng(seed)
    steps = np.arange(num_steps, dtype=np.float64)[:, None] * np.ones((1, num_envs))
    envs = np.ones((num_steps, 1)) * np.arange(num_envs)[None, :]
    obs = np.stack([steps, envs], -1)
    next_obs = np.stack([steps + 0.5, envs], -1)
    return Stream(obs=obs, action=np.sin(steps + envs)[..., None], reward=rng.normal(size=(num_steps, num_envs)),
                  next_obs=next_obs, terminated=terminated.astype(np.float64),
                  truncated=truncated.astype(np.float64), log_prob=rng.normal(size=(num_steps, num_envs)))


def _fill(stream: Stream, capacity: int):
    """A buffer with the episode fields after inserting ``stream`` one vector step at a time."""
    num_steps, num_envs = stream.reward.shape
    buf = replay_buffer.init(capacity, 2, 1, episode_fields=True)
    insert = jax.jit(replay_buffer.insert)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    for t in range(num_steps):
        buf = insert(buf, Transition(obs=f32(stream.obs[t]), action=f32(stream.action[t]),
                                     reward=f32(stream.reward[t]), next_obs=f32(stream.next_obs[t]),
                                     terminated=f32(stream.terminated[t]), log_prob=f32(stream.log_prob[t]),
                                     truncated=f32(stream.truncated[t])))
    return buf


def _np_returns(stream: Stream, window: int, max_truncations=None):
    """Reference: for each step of the last ``window`` vector steps, the first episode end u
    at or after it in its env's column; R_t = sum_{k=t}^{u} gamma^(k-t) r_k
    - alpha sum_{k=t+1}^{u} gamma^(k-t) logp_k (+ gamma^(u-t+1) V(s'_u) if truncated)."""
    w = Stream(*(x[-window:] for x in stream))
    K, n = w.reward.shape
    boot_ok = w.truncated > 0.5
    if max_truncations is not None:  # only the newest max_truncations truncated rows (flat order t*n+e)
        flat = np.flatnonzero(boot_ok.reshape(-1))
        keep = np.zeros(K * n, bool)
        keep[flat[::-1][:max_truncations]] = True
        boot_ok = boot_ok & keep.reshape(K, n)
    R = np.zeros((K, n))
    counted = np.zeros((K, n), bool)
    for e in range(n):
        for t in range(K):
            ends = [u for u in range(t, K) if w.terminated[u, e] > 0.5 or w.truncated[u, e] > 0.5]
            if not ends:
                continue
            u = ends[0]
            if w.truncated[u, e] > 0.5 and not boot_ok[u, e]:
                continue
            g = sum(GAMMA ** (k - t) * w.reward[k, e] for k in range(t, u + 1))
            g -= ALPHA * sum(GAMMA ** (k - t) * w.log_prob[k, e] for k in range(t + 1, u + 1))
            if w.truncated[u, e] > 0.5:
                g += GAMMA ** (u - t + 1) * _np_soft_value(w.next_obs[u, e][None])[0]
            R[t, e], counted[t, e] = g, True
    return R, counted


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _window_returns(buf, num_envs, K, max_truncations=None):
    window = ab.recent_window(buf, num_envs, K)
    filled = ab.window_filled(buf.size, num_envs, K)
    boot, ok = ab._bootstrap_values(window, filled, TRAIN, AGENT, HP, jax.random.key(0), jnp.float32(ALPHA),
                                    max_truncations)
    return ab.soft_returns_to_go(window.reward, window.terminated, window.truncated, window.log_prob, boot, ok,
                                 GAMMA, ALPHA, filled)


# -- the window ---------------------------------------------------------------------------

@pytest.mark.parametrize("capacity", [23, 21, 24])  # capacity % n = 2, 0, 0; 21 = exactly the window
def test_window_reads_last_vector_steps_time_major_across_wraparound(capacity):
    S, n, K = 20, 3, 7  # 60 rows inserted: wraps more than twice
    stream = _stream(S, n, np.zeros((S, n)), np.zeros((S, n)))
    buf = _fill(stream, capacity)
    window = ab.recent_window(buf, n, K)
    np.testing.assert_array_equal(np.asarray(window.obs), stream.obs[-K:].astype(np.float32))
    np.testing.assert_array_equal(np.asarray(window.reward), stream.reward[-K:].astype(np.float32))
    np.testing.assert_array_equal(np.asarray(window.log_prob), stream.log_prob[-K:].astype(np.float32))
    assert np.asarray(ab.window_filled(buf.size, n, K)).all()


def test_window_filled_marks_rows_never_written():
    n, K = 3, 7
    stream = _stream(4, n, np.zeros((4, n)), np.zeros((4, n)))
    buf = _fill(stream, 50)
    filled = np.asarray(ab.window_filled(buf.size, n, K))
    assert not filled[:3].any() and filled[3:].all()  # the last 4 vector steps hold data
    window = ab.recent_window(buf, n, K)
    np.testing.assert_array_equal(np.asarray(window.reward[3:]), stream.reward.astype(np.float32))


# -- returns-to-go ------------------------------------------------------------------------------

def _crafted():
    """20 vector steps, 3 envs, window = the last 7 (global steps 13..19).

    env 0: terminated at 11 (before the window), truncated at 15, running 16..19;
    env 1: terminated at 14, truncated at 19 (the window's last step);
    env 2: terminated at 5 only: its episode runs through the whole window.
    """
    S, n = 20, 3
    term, trunc = np.zeros((S, n)), np.zeros((S, n))
    term[11, 0], trunc[15, 0] = 1, 1
    term[14, 1], trunc[19, 1] = 1, 1
    term[5, 2] = 1
    return _stream(S, n, term, trunc, seed=1)


def test_soft_returns_over_finished_segments_match_numpy_loop():
    stream = _crafted()
    K = 7
    buf = _fill(stream, 23)
    R, counted = _window_returns(buf, 3, K)
    R_ref, counted_ref = _np_returns(stream, K)
    # The crafted cases: env 0 counts 13..15 (an episode begun before the window), not 16..19.
    np.testing.assert_array_equal(counted_ref[:, 0], [1, 1, 1, 0, 0, 0, 0])
    assert counted_ref[:, 1].all() and not counted_ref[:, 2].any()
    np.testing.assert_array_equal(np.asarray(counted), counted_ref)
    np.testing.assert_allclose(np.asarray(R), R_ref, rtol=1e-5, atol=1e-5)


def test_termination_stops_the_return_and_truncation_bootstraps():
    stream = _crafted()
    buf = _fill(stream, 23)
    R = np.asarray(_window_returns(buf, 3, 7)[0])
    # env 1 terminated at global step 14 (window row 1): R = r there, nothing after.
    np.testing.assert_allclose(R[1, 1], stream.reward[14, 1], rtol=1e-6)
    # env 1 truncated at 19 (row 6): R = r + gamma V(true s'), V = mu(s', a') - alpha log pi(a'|s').
    v = _np_soft_value(stream.next_obs[19, 1][None])[0]
    np.testing.assert_allclose(R[6, 1], stream.reward[19, 1] + GAMMA * v, rtol=1e-5)
    # One step earlier the stored behaviour log pi of step 19 enters: r + gamma (R' - alpha logp').
    np.testing.assert_allclose(R[5, 1], stream.reward[18, 1] + GAMMA * (R[6, 1] - ALPHA * stream.log_prob[19, 1]),
                               rtol=1e-5)


@pytest.mark.parametrize("max_truncations", [None, 2, 1000])
def test_random_episodes_match_numpy_loop(max_truncations):
    S, n, K = 40, 4, 15
    rng = np.random.default_rng(7)
    ends = rng.random((S, n)) < 0.15
    kind = rng.random((S, n)) < 0.5
    stream = _stream(S, n, ends & kind, ends & ~kind, seed=3)
    buf = _fill(stream, 67)  # 160 rows into 67: wraps, 67 % 4 = 3
    R, counted = _window_returns(buf, n, K, max_truncations)
    R_ref, counted_ref = _np_returns(stream, K, max_truncations)
    assert counted_ref.any() and not counted_ref.all()
    np.testing.assert_array_equal(np.asarray(counted), counted_ref)
    np.testing.assert_allclose(np.asarray(R), R_ref, rtol=1e-4, atol=1e-4)


def test_too_few_bootstrap_slots_drop_the_oldest_truncated_episodes():
    stream = _crafted()  # two truncations in the window: env 0 at row 2, env 1 at row 6
    buf = _fill(stream, 23)
    _, counted = _window_returns(buf, 3, 7, max_truncations=1)
    counted = np.asarray(counted)
    assert not counted[:, 0].any()  # env 0's truncated episode has no bootstrap value: excluded
    assert counted[:, 1].all()  # env 1's newest truncation kept


def test_measure_bias_is_mean_mu_minus_mean_return_over_counted_steps():
    stream = _crafted()
    buf = _fill(stream, 23)
    cfg = ab.AdaptiveBetaConfig(num_envs=3, window=21, start_after=21)
    m = ab.measure_bias(buf, TRAIN, AGENT, HP, jax.random.key(0), cfg)
    R_ref, counted = _np_returns(stream, 7)
    w_obs, w_act = stream.obs[-7:], stream.action[-7:]
    mu = 0.1 * w_obs[..., 0] + 0.3 * w_obs[..., 1] + 0.5 * w_act[..., 0]
    assert int(m.count) == counted.sum() == 10
    np.testing.assert_allclose(float(m.mean_mu), mu[counted].mean(), rtol=1e-5)
    np.testing.assert_allclose(float(m.mean_return), R_ref[counted].mean(), rtol=1e-5)
    np.testing.assert_allclose(float(m.bias), mu[counted].mean() - R_ref[counted].mean(), rtol=1e-4, atol=1e-5)


def test_measure_bias_needs_the_episode_fields():
    buf = replay_buffer.init(30, 2, 1)
    cfg = ab.AdaptiveBetaConfig(num_envs=3, window=21, start_after=21)
    with pytest.raises(ValueError, match="episode_fields"):
        ab.measure_bias(buf, TRAIN, AGENT, HP, jax.random.key(0), cfg)


# -- the controller ------------------------------------------------------------------------------

def _offset_critic_setup(c):
    """Terminations only, and a critic that returns the realised soft return R + c at
    every stored (s, a): the measured bias is c."""
    S, n, K = 20, 3, 7
    rng = np.random.default_rng(11)
    term = rng.random((S, n)) < 0.3
    term[-1] = True  # every episode of the window finishes
    stream = _stream(S, n, term, np.zeros((S, n)), seed=5)
    R_ref, counted = _np_returns(stream, K)
    table = np.zeros(S * n)
    table[(S - K) * n:] = (R_ref + c).reshape(-1)  # indexed by global step * n + env
    table = jnp.asarray(table, jnp.float32)

    def critic_value(train, obs, action):
        idx = (obs[:, 0] * n + obs[:, 1]).astype(jnp.int32)
        return table[idx], jnp.ones(obs.shape[0])

    agent = AGENT._replace(critic_value=critic_value)
    cfg = ab.AdaptiveBetaConfig(num_envs=n, window=K * n, start_after=K * n, every=3, eta=0.1, beta_max=2.0)
    return _fill(stream, 25), agent, cfg, int(counted.sum())


@pytest.mark.parametrize("c", [5.0, -5.0])
def test_adapt_raises_beta_on_overestimation_and_lowers_it_on_underestimation(c):
    buf, agent, cfg, count = _offset_critic_setup(c)
    adapt = jax.jit(lambda s, b, steps: ab.adapt(s, b, buf, TRAIN, agent, HP, steps, jax.random.key(0), cfg))
    state, beta = ab.init_control_state(), jnp.float32(0.5)
    state, beta = adapt(state, beta, jnp.int32(60))
    np.testing.assert_allclose(float(state.bias), c, rtol=1e-4)
    assert float(state.count) == count and int(state.num_adjustments) == 1
    # First measurement: ma = |c|, so beta moves by exactly eta in the bias's direction.
    np.testing.assert_allclose(float(beta), 0.5 + 0.1 * np.sign(c), rtol=1e-5)
    np.testing.assert_allclose(float(state.ma), abs(c), rtol=1e-4)
    state, beta = adapt(state, beta, jnp.int32(63))
    np.testing.assert_allclose(float(beta), 0.5 + 0.2 * np.sign(c), rtol=1e-5)
    assert int(state.num_adjustments) == 2


def test_beta_stays_in_zero_to_beta_max():
    cfg = ab.AdaptiveBetaConfig(num_envs=1, window=1, start_after=1, eta=0.7, beta_max=1.5)
    step = jax.jit(lambda s, b, bias: ab.controller_step(s, b, bias, jnp.int32(10), cfg)[:2])
    for sign, bound in ((1.0, 1.5), (-1.0, 0.0)):
        state, beta = ab.init_control_state(), jnp.float32(0.5)
        for _ in range(5):
            state, beta = step(state, beta, jnp.float32(sign * 3.0))
            assert 0.0 <= float(beta) <= 1.5
        assert float(beta) == bound


def test_down_scales_only_the_steps_that_lower_beta():
    cfg = ab.AdaptiveBetaConfig(num_envs=1, window=1, start_after=1, eta=0.1, down=0.25)
    step = jax.jit(lambda s, b, bias: ab.controller_step(s, b, bias, jnp.int32(10), cfg)[:2])
    for bias, expected in ((3.0, 0.6), (-3.0, 0.475)):  # first measurement: ma = |bias|, |step| = eta
        _, beta = step(ab.init_control_state(), jnp.float32(0.5), jnp.float32(bias))
        np.testing.assert_allclose(float(beta), expected, rtol=1e-6)


def test_moving_average_starts_at_the_first_abs_bias_then_follows_acc():
    cfg = ab.AdaptiveBetaConfig(num_envs=1, window=1, start_after=1, eta=0.01)
    state, beta = ab.init_control_state(), jnp.float32(0.5)
    assert not bool(state.initialised)
    state, beta, ok = ab.controller_step(state, beta, jnp.float32(-4.0), jnp.int32(3), cfg)
    assert bool(ok) and bool(state.initialised) and float(state.ma) == 4.0
    state, beta2, _ = ab.controller_step(state, beta, jnp.float32(2.0), jnp.int32(3), cfg)
    ma = 0.95 * 4.0 + 0.05 * 2.0
    np.testing.assert_allclose(float(state.ma), ma, rtol=1e-6)
    np.testing.assert_allclose(float(beta2), float(beta) + 0.01 * 2.0 / ma, rtol=1e-6)


def test_no_counted_step_or_nonfinite_bias_changes_nothing():
    cfg = ab.AdaptiveBetaConfig(num_envs=1, window=1, start_after=1, min_count=5)
    state = ab.init_control_state().replace(ma=jnp.float32(2.0), initialised=jnp.bool_(True),
                                            num_adjustments=jnp.int32(4))
    for bias, count in ((3.0, 0), (3.0, 4), (np.nan, 10), (np.inf, 10)):
        new, beta, ok = ab.controller_step(state, jnp.float32(0.7), jnp.float32(bias), jnp.int32(count), cfg)
        assert not bool(ok) and float(beta) == np.float32(0.7)
        assert float(new.ma) == 2.0 and int(new.num_adjustments) == 4
    fresh, _, _ = ab.controller_step(ab.init_control_state(), jnp.float32(0.7), jnp.float32(1.0), jnp.int32(0), cfg)
    assert not bool(fresh.initialised)


def test_window_without_finished_episode_leaves_beta_alone():
    S, n = 20, 3
    stream = _stream(S, n, np.zeros((S, n)), np.zeros((S, n)))  # nothing ever ends
    buf = _fill(stream, 23)
    cfg = ab.AdaptiveBetaConfig(num_envs=n, window=21, start_after=21, every=3)
    state, beta = jax.jit(lambda: ab.adapt(ab.init_control_state(), jnp.float32(0.5), buf, TRAIN, AGENT,
                                           HP, jnp.int32(60), jax.random.key(0), cfg))()
    assert float(state.count) == 0 and int(state.num_adjustments) == 0
    assert float(beta) == 0.5 and not bool(state.initialised)


# -- the schedule, jit and lax.scan ------------------------------------------------------------------------

def test_is_due_once_per_every_transitions_after_start():
    cfg = ab.AdaptiveBetaConfig(num_envs=16, window=32, start_after=3000, every=1000)
    steps = np.arange(16, 10_001, 16)
    due = np.asarray(jax.vmap(lambda s: ab.is_due(s, 16, cfg))(jnp.asarray(steps)))
    np.testing.assert_array_equal(steps[due], [3008, 4000, 5008, 6000, 7008, 8000, 9008, 10000])
    # Called once per chunk of 1008 transitions: still one adjustment per 1000 crossed.
    assert bool(ab.is_due(4032, 1008, cfg)) and not bool(ab.is_due(2016, 1008, cfg))


def test_adapt_inside_lax_scan_adjusts_only_when_due():
    buf, agent, cfg, _ = _offset_critic_setup(2.0)
    cfg = cfg._replace(every=10, start_after=21, eta=0.05)

    def body(carry, env_steps):
        state, beta = carry
        state, beta = ab.adapt(state, beta, buf, TRAIN, agent, HP, env_steps, jax.random.key(1), cfg)
        return (state, beta), (state.num_adjustments, beta)

    steps = jnp.arange(3, 61, 3, dtype=jnp.int32)
    (state, beta), (adjustments, betas) = jax.jit(
        lambda: jax.lax.scan(body, (ab.init_control_state(), jnp.float32(0.5)), steps))()
    expected = [s for s in range(3, 61, 3) if s // 10 > (s - 3) // 10 and s >= 21]  # 21, 30, 42, 51, 60
    adjusted = np.diff(np.asarray(adjustments), prepend=0) > 0
    np.testing.assert_array_equal(np.asarray(steps)[adjusted], expected)
    assert int(state.num_adjustments) == len(expected)
    np.testing.assert_allclose(float(beta), 0.5 + 0.05 * len(expected), rtol=1e-5)
    # Between adjustments beta is carried through unchanged.
    np.testing.assert_allclose(np.asarray(betas), 0.5 + 0.05 * np.cumsum(adjusted), rtol=1e-5)


def test_adapt_vmaps_over_runs():
    """Two runs (critic offsets +2 and -2) batched; env_steps shared (unbatched)."""
    buf_p, agent_p, cfg, _ = _offset_critic_setup(2.0)
    c = jnp.asarray([2.0, -2.0], jnp.float32)

    def one(c_run, beta):
        critic = lambda train, obs, action: (agent_p.critic_value(train, obs, action)[0] - 2.0 + c_run,
                                             jnp.ones(obs.shape[0]))
        agent = agent_p._replace(critic_value=critic)
        return ab.adapt(ab.init_control_state(), beta, buf_p, TRAIN, agent, HP, jnp.int32(60), jax.random.key(0),
                        cfg)[1]

    betas = jax.jit(jax.vmap(one))(c, jnp.asarray([0.5, 0.5], jnp.float32))
    np.testing.assert_allclose(np.asarray(betas), [0.6, 0.4], rtol=1e-5)


# -- configuration ------------------------------------------------------------------------------------

def test_make_config_defaults_for_16_envs_and_1000_step_episodes():
    cfg = ab.make_config(16, 1000, 10_000)
    assert cfg.window == 32_000 and cfg.num_steps == 2000 and cfg.start_after == 42_000
    assert cfg.every == 1000 and cfg.max_truncations == 32


def test_uniform_log_prob_is_the_warmup_density():
    assert loop.random_action_log_prob(3) == pytest.approx(np.log(1 / 8))


def test_adapt_runs_with_the_real_stac_agent_under_jit():
    """The Agent interface (act with the traced dropout rate, critic_value, log_prob) as make_stac builds it."""
    import dataclasses

    from stac_brax.algos.stac import make_stac
    from tests.conftest import TINY

    agent = make_stac(dataclasses.replace(TINY, hidden=(8, 8)), 2, 1)
    train = agent.init(jax.random.key(0))
    stream = _crafted()
    buf = _fill(stream, 23)
    cfg = ab.AdaptiveBetaConfig(num_envs=3, window=21, start_after=21, every=3, max_truncations=3)
    state, beta = jax.jit(lambda: ab.adapt(ab.init_control_state(), agent.hparams.beta, buf, train, agent,
                                           agent.hparams, jnp.int32(60), jax.random.key(1), cfg))()
    assert float(state.count) == 10 and int(state.num_adjustments) == 1
    assert np.isfinite(float(state.bias))
    assert float(beta) == pytest.approx(0.5 + 0.01 * np.sign(float(state.bias)), rel=1e-5)


# -- in the training loop (--beta auto) ---------------------------------------------

import dataclasses as _dataclasses

import pytest as _pytest

from stac_brax import config as _config
from stac_brax import report as _report
from stac_brax import runner as _runner
from tests.conftest import TINY as _TINY
from tests.conftest import snapshot_checkpoint as _snapshot_checkpoint
from tests.conftest import compiled_programs as _compiled_programs
from tests.conftest import without_timings as _without_timings

# A window of 100 vector steps: adjustments at 1000, 2000 and 3000 transitions.
AUTO = _dataclasses.replace(_TINY, beta="auto", beta_auto_window=400, checkpoint_every=800)


@_pytest.fixture(scope="module")
def auto_programs():
    return _compiled_programs(AUTO)


@pytest.mark.slow  # minutes of training on 2 cores: `pytest -m slow`
def test_auto_beta_moves_within_bounds_is_logged_and_resumes_exactly(auto_programs, tmp_path):
    setup, compiled = auto_programs
    snapshot = tmp_path / "interrupted"
    with _snapshot_checkpoint(1600, snapshot):
        full = _runner.train(AUTO, out=str(tmp_path / "full"), progress=False, setup=setup, compiled=compiled)

    betas = [row["beta"] for row in full.rows]
    assert [row["beta_adjustments"] for row in full.rows] == [1.0, 2.0, 3.0]  # adjustments so far
    assert all(0.0 <= b <= AUTO.beta_auto_max for b in betas) and betas[0] != AUTO.beta_auto_start
    for row in full.rows:  # each step is eta * bias / ma, at most eta / ma_coef
        assert row["beta_bias_steps"] > 0 and row["beta_bias_ma"] > 0
        assert abs(row["beta_bias"] - (row["beta_mu"] - row["beta_return"])) < 1e-3 * (1 + abs(row["beta_bias"]))
    assert float(full.loop_state.hparams.beta) == betas[-1]
    assert int(full.loop_state.rule_state.num_adjustments) == 3

    resumed = _runner.train(AUTO, progress=False, setup=setup, compiled=compiled, resume=str(snapshot))
    assert _without_timings(resumed.rows) == _without_timings(full.rows)
    for a, b in ((resumed.loop_state.rule_state, full.loop_state.rule_state),
                 (resumed.loop_state.hparams.beta, full.loop_state.hparams.beta)):
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))

    assert full.summary["final_beta"] == betas[-1]
    written = _report.write_report([tmp_path / "full"], tmp_path / "report")
    assert tmp_path / "report" / f"beta_{AUTO.env}.png" in written
    from stac_brax import evaluate  # the trained agent loads for evaluation (no buffer there)

    loaded = evaluate.load_run(tmp_path / "full")
    np.testing.assert_array_equal(np.asarray(loaded.train.log_alpha), np.asarray(full.loop_state.train.log_alpha))


@_pytest.mark.parametrize("changes, message", [
    ({"algo": "sac"}, "--algo sac has no beta"),
    ({"loop": "python"}, "needs --loop fused"),
    ({"beta_auto_window": 402}, "multiple of --num_envs"),
    ({"beta_auto_window": 20_000}, "raise --total_steps"),
    ({"beta_auto_window": 2000, "buffer_size": 1000}, "raise --buffer_size"),
    ({"beta_auto_start": 3.0}, "--beta_auto_start must lie in"),
    ({"beta_auto_rate": -0.1}, "--beta_auto_rate"),
    ({"beta_auto_down": 0.0}, "--beta_auto_down must lie in"),
    ({"beta_auto_down": 1.5}, "--beta_auto_down must lie in"),
    ({"sweep": ("beta=0,0.5",)}, "drop beta from --sweep"),
    ({"beta": "sometimes"}, "a finite number >= 0, auto or bandit"),
    ({"beta": -1.0}, "a finite number >= 0, auto or bandit"),
])
def test_bad_auto_settings_are_refused_in_one_line(changes, message):
    with _pytest.raises(_config.ConfigError, match=message) as err:
        _config.validate(_dataclasses.replace(AUTO, **changes).resolved(action_size=1))
    assert "\n" not in str(err.value)


def test_a_fixed_beta_config_sets_the_rule_settings_aside():
    # what evaluation loads: the learned beta's start, none of the rule's own settings
    fixed = _dataclasses.replace(AUTO, beta_auto_start=0.3).with_fixed_beta()
    assert fixed.beta == 0.3 and fixed.beta_auto_window is None and fixed.beta_auto_start == 0.5
    _config.validate(fixed.resolved(action_size=1))


def test_auto_beta_takes_a_sweep_over_other_flags():
    _config.validate(_dataclasses.replace(AUTO, sweep=("dropout=0,0.01",)).resolved(action_size=1))


def test_the_rules_flags_reach_its_settings():
    cfg = _dataclasses.replace(AUTO, beta_auto_rate=0.02, beta_auto_down=0.25, beta_auto_max=1.5).resolved(action_size=1)
    rule = ab.for_run(cfg)
    assert (rule.eta, rule.down, rule.beta_max) == (0.02, 0.25, 1.5)
    assert _dataclasses.replace(AUTO, beta_auto_down=0.25).with_fixed_beta().beta_auto_down == 1.0
