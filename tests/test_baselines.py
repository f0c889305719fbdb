"""The paper's baselines (SAC, DroQ, TQC, TOP-SAC, REDQ): their losses and targets
on hand-computed examples, TOP's bandit, their configs, and each one learning
the TINY task end to end through the shared loop, evaluation and run directory."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stac_brax import run_io, runner
from stac_brax.algos import AGENTS
from stac_brax.algos.common import quantile_huber_loss, soft_bellman_target
from stac_brax.algos.sac import clipped_target, mse_ensemble_loss
from stac_brax.algos.topsac import TOP_ARMS, top_belief
from stac_brax.bandit import bandit_draw, bandit_episode_end, bandit_on_episodes, init_bandit
from stac_brax.algos.tqc import truncated_atoms
from stac_brax.config import Config, ConfigError, validate
from stac_brax.replay_buffer import Transition
from tests.conftest import TINY
from tests.test_training import _random_policy_return

BASELINES = ("sac", "droq", "tqc", "topsac", "redq")
OBS, ACT, B = 4, 1, 8


def _cfg(algo, **kw):
    kw.setdefault("dropout", None)  # the algorithm's own default
    return dataclasses.replace(TINY, algo=algo, **kw).resolved(ACT)


def _batch(reward=0.0, terminated=0.0):
    k = jax.random.split(jax.random.key(3), 3)
    return Transition(obs=jax.random.normal(k[0], (B, OBS)), action=jax.random.uniform(k[1], (B, ACT), minval=-1),
                      reward=jnp.full((B,), reward), next_obs=jax.random.normal(k[2], (B, OBS)),
                      terminated=jnp.full((B,), terminated))


def _constant_critics(state, values):
    """Target critics whose member n outputs ``values[n]`` (shape (N, outputs)) everywhere,
    and a temperature of ~0 so that the target is r + gamma * (critic part) alone."""

    def set_head(params):
        head = params["params"]["members"]["Dense_0"]
        head = {"kernel": jnp.zeros_like(head["kernel"]), "bias": jnp.asarray(values, jnp.float32)}
        members = dict(params["params"]["members"], Dense_0=head)
        return {"params": dict(params["params"], members=members)}

    return state.replace(target_critic_params=set_head(state.target_critic_params),
                         log_alpha=jnp.asarray(-30.0, jnp.float32))


def _target(agent, state, batch, seed=0):
    k1, k2 = jax.random.split(jax.random.key(seed))
    return jax.jit(agent.td_target)(state, batch, k1, k2, agent.hparams)


# -- hand-computed losses and targets ---------------------------------------------

def test_soft_bellman_and_clipped_targets_by_hand():
    reward, terminated = jnp.array([1.0, 2.0]), jnp.array([0.0, 1.0])
    next_q = jnp.array([[3.0, 5.0], [4.0, 1.0]])  # (critics, batch): min = [3, 1]
    logp = jnp.array([0.5, 0.2])
    y = clipped_target(reward, terminated, next_q, logp, 0.9, 0.1)
    np.testing.assert_allclose(y, [1.0 + 0.9 * (3.0 - 0.05), 2.0], rtol=1e-6)  # terminal: no bootstrap
    # Per-atom targets broadcast r, d and log pi over the atoms.
    y = soft_bellman_target(reward, terminated, jnp.array([[1.0, 2.0], [7.0, 8.0]]), logp, 0.5, 1.0)
    np.testing.assert_allclose(y, [[1.0 + 0.5 * 0.5, 1.0 + 0.5 * 1.5], [2.0, 2.0]], rtol=1e-6)


def test_mse_ensemble_loss_by_hand():
    pred = jnp.array([[1.0, 2.0], [3.0, 4.0]])
    assert float(mse_ensemble_loss(pred, jnp.array([1.0, 1.0]))) == pytest.approx(0.5 + 6.5)


def test_quantile_huber_loss_by_hand():
    # tau = [0.25, 0.75]; pairs (pred, target): (0,1) u=1 -> 0.25*0.5; (0,4) u=4 -> 0.25*3.5;
    # (2,1) u=-1 -> 0.25*0.5; (2,4) u=2 -> 0.75*1.5. Mean of the four: 0.5625.
    pred, target = jnp.array([[[0.0, 2.0]]]), jnp.array([[1.0, 4.0]])
    assert float(quantile_huber_loss(pred, target)) == pytest.approx(0.5625)
    # Summed over critics: a second identical critic doubles it.
    assert float(quantile_huber_loss(jnp.concatenate([pred, pred]), target)) == pytest.approx(1.125)


def test_tqc_truncation_by_hand():
    next_z = jnp.array([[[1.0, 4.0, 6.0]], [[2.0, 3.0, 9.0]]])  # 2 critics x 3 quantiles, batch 1
    np.testing.assert_array_equal(truncated_atoms(next_z, 1), [[1.0, 2.0, 3.0, 4.0]])  # top 1*2 dropped
    np.testing.assert_array_equal(truncated_atoms(next_z, 0), [[1.0, 2.0, 3.0, 4.0, 6.0, 9.0]])


def test_tqc_agent_target_drops_the_top_quantiles():
    cfg = _cfg("tqc", env="humanoid", hidden=(8, 8))  # Table 5 preset: 12 of 25 dropped per critic
    assert cfg.quantile_drop == 12
    agent = AGENTS["tqc"](cfg, OBS, ACT)
    values = jnp.arange(125, dtype=jnp.float32).reshape(5, 25)  # pooled atoms 0..124
    state = _constant_critics(agent.init(jax.random.key(0)), values)
    y = _target(agent, state, _batch(reward=1.0))
    assert y.shape == (B, (25 - 12) * 5)
    np.testing.assert_allclose(y[0], 1.0 + 0.99 * jnp.arange(65.0), rtol=1e-5)  # the 65 smallest atoms


def test_sac_and_droq_targets_take_the_min_of_the_twin_critics():
    for algo in ("sac", "droq"):
        agent = AGENTS[algo](_cfg(algo, hidden=(8, 8)), OBS, ACT)
        state = _constant_critics(agent.init(jax.random.key(0)), [[3.0], [5.0]])
        np.testing.assert_allclose(_target(agent, state, _batch(reward=1.0)), 1.0 + 0.99 * 3.0, rtol=1e-5)
        np.testing.assert_allclose(_target(agent, state, _batch(reward=1.0, terminated=1.0)), 1.0)


def test_droq_target_critics_use_dropout():
    cfg = _cfg("droq", hidden=(8, 8))
    assert cfg.dropout == 0.01
    agent = AGENTS["droq"](cfg, OBS, ACT)
    state, batch = agent.init(jax.random.key(0)), _batch()
    k_next = jax.random.key(5)
    y1 = agent.td_target(state, batch, k_next, jax.random.key(1), agent.hparams)
    y2 = agent.td_target(state, batch, k_next, jax.random.key(2), agent.hparams)
    assert not np.allclose(y1, y2)  # different dropout masks in the target critics
    off = AGENTS["droq"](dataclasses.replace(cfg, target_dropout=False), OBS, ACT)
    np.testing.assert_array_equal(off.td_target(state, batch, k_next, jax.random.key(1), off.hparams),
                                  off.td_target(state, batch, k_next, jax.random.key(2), off.hparams))


def test_redq_target_is_the_min_of_a_random_pair_of_ten():
    agent = AGENTS["redq"](_cfg("redq", hidden=(8, 8)), OBS, ACT)
    state = _constant_critics(agent.init(jax.random.key(0)), jnp.arange(10.0)[:, None])
    batch = _batch()

    def first_target(key):  # one draw of the pair per key
        k1, k2 = jax.random.split(key)
        return agent.td_target(state, batch, k1, k2, agent.hparams)[0]

    mins = np.asarray(jax.jit(jax.vmap(first_target))(jax.random.split(jax.random.key(0), 300))) / 0.99
    np.testing.assert_allclose(mins, np.round(mins), atol=1e-4)  # each is one critic's value
    assert mins.max() <= 8.0 + 1e-4  # the min of two distinct critics is never the largest
    # E[min of a random pair of 0..9] = sum_k k (9 - k) / 45 = 8/3 (the min of all ten would be 0).
    assert abs(mins.mean() - 8.0 / 3.0) < 0.5, mins.mean()
    assert len(set(np.round(mins))) > 4


def test_top_belief_and_target_by_hand():
    z = jnp.array([[[1.0, 3.0]], [[3.0, 7.0]]])  # 2 critics, batch 1, 2 quantiles: mu [2, 5]
    # TOP's sigma: sqrt((z1 - mu)^2 + (z2 - mu)^2) = [sqrt(2), sqrt(8)]
    np.testing.assert_allclose(top_belief(z, -0.5), [[2.0 - 0.5 * np.sqrt(2.0), 5.0 - 0.5 * np.sqrt(8.0)]], rtol=1e-6)
    np.testing.assert_allclose(top_belief(z, 0.0), [[2.0, 5.0]])
    # In the agent: target per quantile with the current arm's beta.
    agent = AGENTS["topsac"](_cfg("topsac", hidden=(8, 8)), OBS, ACT)
    values = jnp.stack([jnp.full((25,), 1.0), jnp.full((25,), 3.0)])  # mu 2, sigma sqrt(2) at every quantile
    state = _constant_critics(agent.init(jax.random.key(0)), values)
    for arm, beta in enumerate(TOP_ARMS):
        s = state.replace(bandit=state.bandit.replace(arm=jnp.asarray(arm, jnp.int32)))
        y = _target(agent, s, _batch(reward=1.0))
        assert y.shape == (B, 25)
        np.testing.assert_allclose(y, 1.0 + 0.99 * (2.0 + beta * np.sqrt(2.0)), rtol=1e-5)


# -- TOP's bandit -----------------------------------------------------------------

class _TOPExpWeights:
    """TOP's ExpWeights.update_dists (tedmoskovitz/TOP, bandit.py) in NumPy, as the reference;
    plus the 1e-4 this project adds to the std."""

    def __init__(self, arms=3, window=10, lr=0.1, decay=0.9):
        self.w, self.buffer, self.window, self.lr, self.decay = np.zeros(arms), [], window, lr, decay

    def update(self, arm, feedback):
        self.buffer = (self.buffer + [feedback])[-self.window:]
        feedback -= np.mean(self.buffer)
        norm = np.std(self.buffer) + 1e-4 if len(self.buffer) > 1 else 1.0
        self.w[arm] *= self.decay
        self.w[arm] += self.lr * (feedback / norm) / max(np.exp(self.w[arm]), 1e-4)


def test_bandit_update_by_hand():
    b = init_bandit(jax.random.key(0), len(TOP_ARMS))
    b = bandit_episode_end(b, 10.0)  # first episode: feedback 10 - 0, alone in its window, centred to 0
    np.testing.assert_array_equal(b.log_weights, [0.0, 0.0, 0.0])
    assert int(b.num_feedback) == 1 and float(b.prev_return) == 10.0
    b = bandit_episode_end(b.replace(arm=jnp.asarray(1, jnp.int32)), 14.0)
    # feedback 4, window [10, 4]: mean 7, std 3 -> f = -3 / 3.0001; l[1] = 0.9*0 + 0.1 f / exp(0)
    np.testing.assert_allclose(b.log_weights, [0.0, 0.1 * -3.0 / 3.0001, 0.0], rtol=1e-5)
    b = bandit_episode_end(b.replace(arm=jnp.asarray(0, jnp.int32)), 12.0)
    # feedback -2, window [10, 4, -2]: mean 4, population std sqrt(24)
    np.testing.assert_allclose(b.log_weights[0], 0.1 * -6.0 / (np.sqrt(24.0) + 1e-4), rtol=1e-5)
    assert int(b.num_feedback) == 3 and float(b.prev_return) == 12.0


def test_bandit_matches_tops_expweights_over_many_episodes():
    rng = np.random.default_rng(0)
    returns, arms = rng.normal(100.0, 30.0, 40), rng.integers(0, 3, 40)
    ref, prev = _TOPExpWeights(), 0.0
    b = init_bandit(jax.random.key(0), len(TOP_ARMS))
    for ret, arm in zip(returns, arms):
        b = bandit_episode_end(b.replace(arm=jnp.asarray(arm, jnp.int32)), float(ret))
        ref.update(arm, float(ret) - prev)  # TOP: feedback = episode_reward - prev_episode_reward
        prev = float(ret)
        np.testing.assert_allclose(b.log_weights, ref.w, rtol=1e-4, atol=1e-6)


def test_bandit_window_keeps_the_last_ten_feedbacks():
    b = init_bandit(jax.random.key(0), len(TOP_ARMS))
    for ret in range(1, 14):  # 13 feedbacks: 1, then ret^2 - (ret - 1)^2 = 2 ret - 1
        b = bandit_episode_end(b, float(ret * ret))
    np.testing.assert_allclose(sorted(np.asarray(b.feedback)), sorted(2.0 * np.arange(4, 14) - 1.0))


def test_bandit_arm_choice_follows_its_weights():
    b = init_bandit(jax.random.key(1), len(TOP_ARMS)).replace(log_weights=jnp.array([0.0, 8.0, 0.0]))
    arms = []
    for _ in range(200):  # draws only, so the weights stay fixed
        b = bandit_draw(b)
        arms.append(int(b.arm))
    assert np.mean(np.array(arms) == 1) > 0.97  # softmax([0, 8, 0])[1] = 0.9993
    b = init_bandit(jax.random.key(2), len(TOP_ARMS))
    counts = np.bincount([int((b := bandit_draw(b)).arm) for _ in range(300)], minlength=3)
    assert counts.min() > 60  # equal weights: each arm about a third of the time


def test_bandit_on_episodes_uses_only_finished_envs_in_order():
    b = init_bandit(jax.random.key(0), len(TOP_ARMS))
    same = bandit_on_episodes(b, jnp.array([5.0, 6.0]), jnp.array([0.0, 0.0]))
    for x, y in zip(jax.tree_util.tree_leaves(same), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)
    b = bandit_on_episodes(b, jnp.array([5.0, 6.0, 9.0]), jnp.array([1.0, 0.0, 1.0]))
    # Feedbacks 5 - 0 and 9 - 5; the unfinished env's 6 is skipped.
    assert int(b.num_feedback) == 2 and float(b.prev_return) == 9.0
    np.testing.assert_array_equal(b.feedback[:2], [5.0, 4.0])


def test_bandit_rounds_feed_the_mean_of_each_round_of_episodes():
    """TOP-SAC with n envs: one feedback (and one new arm) per n ended episodes, whichever envs end them."""
    b = init_bandit(jax.random.key(0), len(TOP_ARMS))
    arm = int(b.arm)
    b = bandit_on_episodes(b, jnp.array([5.0, 6.0, 9.0]), jnp.array([1.0, 1.0, 1.0]), round_size=2)
    # The first round, 5 and 6, feeds 5.5 - 0; 9 waits for the next round.
    assert int(b.num_feedback) == 1 and float(b.prev_return) == 5.5 and b.feedback[0] == 5.5
    assert float(b.round_sum) == 9.0 and int(b.round_count) == 1
    held = int(b.arm)
    b = bandit_on_episodes(b, jnp.array([0.0, 4.0, 0.0]), jnp.array([0.0, 1.0, 0.0]), round_size=2)
    assert int(b.num_feedback) == 2 and float(b.prev_return) == 6.5 and b.feedback[1] == 1.0
    assert int(b.round_count) == 0 and held in range(3) and arm in range(3)


# -- config --------------------------------------------------------------------------

def test_baseline_config_defaults_and_validation():
    assert _cfg("droq").dropout == 0.01 and _cfg("sac").dropout == 0.0 and _cfg("stac").dropout == 0.01
    assert _cfg("sac", dropout=0.05).dropout == 0.05  # an explicit --dropout wins
    drops = {env: Config(env=env, algo="tqc").resolved(3).quantile_drop for env in
             ("ant", "BipedalWalker-v3", "BipedalWalkerHardcore-v3", "halfcheetah", "hopper", "humanoid",
              "inverted_double_pendulum", "walker2d")}
    assert list(drops.values()) == [5, 3, 1, 0, 5, 12, 3, 5]
    assert Config(env="inverted_pendulum", algo="tqc").resolved(1).quantile_drop == 2
    for bad, match in ((dict(algo="td3"), "unknown algo 'td3'"), (dict(quantile_drop=25), "--quantile_drop")):
        with pytest.raises(ConfigError, match=match) as err:
            validate(dataclasses.replace(TINY, **bad).resolved(1))
        assert "\n" not in str(err.value)


# -- end to end ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def random_return():
    return _random_policy_return(runner.prepare(TINY).env)


@pytest.mark.slow  # minutes of training on 2 cores: `pytest -m slow`
@pytest.mark.parametrize("algo", BASELINES)
def test_baseline_learns_the_tiny_task(algo, random_return, tmp_path):
    """Each baseline ends the TINY run above 5x the random policy's return (4.7).

    Measured final eval returns over seeds 0-4 (one machine): sac 91.5-136.0,
    droq 75.5-163.2, tqc 88.8-105.0, topsac 73.8-139.5, redq 83.5-191.8; the
    worst seed of any baseline clears the bar (23.4) by 3.1x.
    """
    cfg = dataclasses.replace(TINY, algo=algo, dropout=None, beta=None)
    write = algo == "topsac"  # one baseline also through the run directory and checkpoint
    result = runner.train(cfg, out=str(tmp_path / algo), progress=False, write=write)
    final = result.rows[-1]["eval_return"]
    assert final > 5 * random_return, (algo, final, random_return)
    assert result.summary["updates"] == TINY.total_steps - TINY.start_steps + TINY.num_envs
    row = result.rows[-1]
    for name in ("critic_loss", "mu", "sigma", "alpha", "value_error", "train_return"):
        assert np.isfinite(row[name]), name
    if algo == "topsac":
        bandit = result.loop_state.train.bandit
        assert int(bandit.num_feedback) > 0  # the bandit learned inside the compiled loop
        assert min(TOP_ARMS) <= row["beta"] <= max(TOP_ARMS)  # the chunk's mean of the arms in use
        setup = runner.prepare(cfg)
        restored = run_io.load_checkpoint(result.run_dir / "checkpoint.msgpack",
                                          setup.agent.init(jax.random.key(0)))
        for a, b in zip(jax.tree_util.tree_leaves(restored), jax.tree_util.tree_leaves(result.loop_state.train)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
