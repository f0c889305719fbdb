"""--beta bandit: TOP's exponential-weights bandit choosing STAC's beta among arms,
inside the compiled loop (its bandit itself is tested against TOP's code in
test_baselines)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stac_brax import bandit, cli, config, loop, report, runner
from stac_brax.algos import beta_bandit, make_agent
from tests.conftest import TINY, compiled_programs, snapshot_checkpoint, without_timings

ARMS = (0.0, 0.5, 2.0)
# Short episodes (50 steps x 4 envs) so that the bandit sees dozens of them in 3000 transitions.
BANDIT = dataclasses.replace(TINY, beta="bandit", beta_bandit_arms=ARMS, episode_length=50, checkpoint_every=2000)


@pytest.fixture(scope="module")
def bandit_programs():
    return compiled_programs(BANDIT)


@pytest.mark.slow  # minutes of training on 2 cores: `pytest -m slow`
def test_the_bandit_sets_beta_after_every_episode_logs_it_and_resumes_exactly(bandit_programs, tmp_path):
    setup, compiled = bandit_programs
    snapshot = tmp_path / "interrupted"
    with snapshot_checkpoint(2000, snapshot):
        full = runner.train(BANDIT, out=str(tmp_path / "full"), progress=False, setup=setup, compiled=compiled)

    rows = full.rows
    betas = [row["beta"] for row in rows]
    assert set(betas) <= set(ARMS)
    ls = full.loop_state
    assert float(ls.hparams.beta) == ARMS[int(ls.rule_state.arm)] == betas[-1]  # the beta in use is its arm's
    # 3000 transitions of 4 envs whose episodes last at most 50 steps: 60 episodes or more.
    assert int(ls.rule_state.num_feedback) == rows[-1]["beta_bandit_feedbacks"] >= 60
    # Fed dozens of episode returns, the scores have moved apart from their equal start.
    assert np.ptp(np.asarray(ls.rule_state.log_weights)) > 0
    probs = np.exp(np.asarray(ls.rule_state.log_weights, np.float64))
    expected = float(np.dot(probs / probs.sum(), ARMS))
    assert abs(rows[-1]["beta_expected"] - expected) < 1e-5
    assert full.summary["final_beta_expected"] == rows[-1]["beta_expected"]

    resumed = runner.train(BANDIT, progress=False, setup=setup, compiled=compiled, resume=str(snapshot))
    assert without_timings(resumed.rows) == without_timings(rows)
    for x, y in zip(jax.tree_util.tree_leaves((resumed.loop_state.rule_state, resumed.loop_state.hparams)),
                    jax.tree_util.tree_leaves((ls.rule_state, ls.hparams))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))

    assert full.summary["final_beta"] == betas[-1]
    written = report.write_report([tmp_path / "full"], tmp_path / "report")
    assert tmp_path / "report" / f"beta_{BANDIT.env}.png" in written


@pytest.mark.slow  # compiles its own programs for a minute on 2 cores: `pytest -m slow`
def test_every_finished_episode_feeds_the_bandit_once(bandit_programs):
    """Warm-up episodes included, as in TOP, which feeds its bandit after every episode."""
    setup, compiled = bandit_programs
    ls = compiled.init(jax.random.key(0), setup.agent.hparams)
    assert float(ls.hparams.beta) == ARMS[int(ls.rule_state.arm)]  # from the start
    total = 0.0
    for _ in range(4):  # 800 transitions: the warm-up's 500 and 300 of training
        before = int(ls.rule_state.num_feedback)
        ls, metrics = compiled.chunk(ls)
        assert float(metrics["beta_bandit_feedbacks"]) - before == float(metrics["episodes"])
        assert float(metrics["beta"]) == float(ls.hparams.beta) == ARMS[int(ls.rule_state.arm)]
        total += float(metrics["episodes"])
    assert total >= 16


@pytest.mark.slow  # minutes of training on 2 cores: `pytest -m slow`
def test_a_vector_steps_episodes_update_the_bandit_one_by_one_in_env_order(bandit_programs):
    """bandit_on_episodes (the loop's call) equals TOP's per-episode update, episode by episode."""
    setup, _ = bandit_programs
    cfg = setup.cfg
    ls = loop.init_loop_state(cfg, setup.env, setup.agent, jax.random.key(3))
    returns = jnp.array([5.0, -2.0, 7.0, 1.0])
    done = jnp.array([1.0, 0.0, 1.0, 1.0])
    fed = bandit.bandit_on_episodes(ls.rule_state, returns, done)
    by_hand = ls.rule_state
    for r, d in zip(returns, done):
        if d:
            by_hand = bandit.bandit_episode_end(by_hand, r)
    for x, y in zip(jax.tree_util.tree_leaves(fed), jax.tree_util.tree_leaves(by_hand)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert int(fed.num_feedback) == 3 and float(fed.prev_return) == 1.0


def _data(key):
    return tuple(np.asarray(jax.random.key_data(key)).ravel().tolist())


@pytest.mark.slow  # minutes of training on 2 cores: `pytest -m slow`
def test_the_bandit_draws_its_own_key_and_leaves_the_runs_other_draws_alone(bandit_programs):
    setup, _ = bandit_programs
    fixed = dataclasses.replace(setup.cfg, beta=0.5)
    key = jax.random.key(11)
    # Its key is none of the keys the run's init splits off, nor their own first splits.
    taken = set()
    for k in jax.random.split(key, 3):
        taken.add(_data(k))
        taken.update(_data(kk) for kk in jax.random.split(k, 8))
    own = jax.random.fold_in(key, beta_bandit.BANDIT_KEY_TAG)
    assert not ({_data(own)} | {_data(k) for k in jax.random.split(own, 2)}) & taken
    with_bandit = loop.init_loop_state(setup.cfg, setup.env, setup.agent, key)
    without = loop.init_loop_state(fixed, setup.env, make_agent(fixed, setup.env.observation_size,
                                                                setup.env.action_size), key)
    assert without.rule_state is None
    for x, y in zip(jax.tree_util.tree_leaves((with_bandit.train, with_bandit.env_state, with_bandit.key)),
                    jax.tree_util.tree_leaves((without.train, without.env_state, without.key))):
        np.testing.assert_array_equal(np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(
            x.dtype, jax.dtypes.prng_key) else x), np.asarray(jax.random.key_data(y) if jax.dtypes.issubdtype(
            y.dtype, jax.dtypes.prng_key) else y))
    # Seeds start from arms of their own draws.
    arms = {int(loop.init_loop_state(setup.cfg, setup.env, setup.agent, jax.random.key(s)).rule_state.arm)
            for s in range(12)}
    assert len(arms) > 1


@pytest.mark.slow  # minutes of training on 2 cores: `pytest -m slow`
def test_seeds_batched_in_one_program_each_run_their_own_bandit(tmp_path):
    cfg = dataclasses.replace(BANDIT, seeds=2, total_steps=1000, eval_every=1000, checkpoint_every=None)
    batch = runner.train(cfg, out=str(tmp_path / "batch"), progress=False)
    ls = batch.loop_state
    assert ls.rule_state.arm.shape == (2,) and ls.hparams.beta.shape == (2,)
    np.testing.assert_array_equal(np.asarray(ls.hparams.beta), np.asarray(ARMS)[np.asarray(ls.rule_state.arm)])
    assert not np.array_equal(np.asarray(ls.rule_state.log_weights[0]), np.asarray(ls.rule_state.log_weights[1]))
    assert [rows[-1]["beta"] for rows in batch.rows] == [float(b) for b in ls.hparams.beta]


def test_the_cli_takes_bandit_and_its_arms():
    args = vars(cli.build_parser().parse_args(["--beta", "bandit", "--beta_bandit_arms", "0,0.5,1"]))
    assert args["beta"] == "bandit" and args["beta_bandit_arms"] == (0.0, 0.5, 1.0)
    cfg = dataclasses.replace(BANDIT, beta_bandit_arms=(0.0, 0.5, 1.0))
    assert config.Config.from_dict(cfg.to_dict()) == cfg  # config.json round trip keeps a tuple


@pytest.mark.parametrize("changes, message", [
    ({"algo": "sac"}, "--algo sac has no beta"),
    ({"loop": "python"}, "needs --loop fused"),
    ({"sweep": ("beta=0,0.5",)}, "drop beta from --sweep"),
    ({"beta_bandit_arms": (0.5,)}, "two or more finite numbers >= 0"),
    ({"beta_bandit_arms": (0.0, -1.0)}, "two or more finite numbers >= 0"),
    ({"beta_bandit_arms": (0.0, float("nan"))}, "two or more finite numbers >= 0"),
])
def test_bad_bandit_settings_are_refused_in_one_line(changes, message):
    with pytest.raises(config.ConfigError, match=message) as err:
        config.validate(dataclasses.replace(BANDIT, **changes).resolved(action_size=1))
    assert "\n" not in str(err.value)


def test_a_sweep_over_other_flags_is_accepted():
    config.validate(dataclasses.replace(BANDIT, sweep=("dropout=0,0.01",)).resolved(action_size=1))
