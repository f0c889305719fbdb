"""End to end on a real MJX task: STAC learns, runs are reproducible, files are written."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stac_brax import run_io, runner
from stac_brax.agent import TrainState
from tests.conftest import TINY, without_timings


@pytest.fixture(scope="module")
def setup(tiny_setup):
    return tiny_setup


@pytest.fixture(scope="module")
def compiled(tiny_compiled):
    return tiny_compiled


@pytest.fixture(scope="module")
def first_run(tiny_run):
    return tiny_run


def _random_policy_return(env, episodes=16, horizon=TINY.episode_length):
    """Mean return of uniformly random actions over one episode per env."""

    def run(key):
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, episodes))

        def body(carry, k):
            state, alive, ret = carry
            action = jax.random.uniform(k, (episodes, env.action_size), minval=-1, maxval=1)
            state = jax.vmap(env.step)(state, action)
            return (state, alive * (1 - state.done), ret + alive * state.reward), None

        init = (state, jnp.ones(episodes), jnp.zeros(episodes))
        (_, _, ret), _ = jax.lax.scan(body, init, jax.random.split(k_act, horizon))
        return jnp.mean(ret)

    return float(jax.jit(run)(jax.random.key(123)))


# The TINY run's final eval return over seeds 0-4 (same settings, one machine):
# 97.0, 76.5, 103.5, 181.5, 142.0 (random actions: 4.7). It swings by 2x from
# eval to eval and, through float rounding that training amplifies, from CPU to
# CPU, so the bar is one the worst of those seeds clears by 2.7x.
LEARNED_OVER_RANDOM = 6


def test_stac_learns_well_above_random(setup, first_run):
    """STAC ends the TINY run at more than 6x the random policy's return (see above)."""
    random_return = _random_policy_return(setup.env)
    final = first_run.rows[-1]["eval_return"]
    assert final > LEARNED_OVER_RANDOM * random_return, (final, random_return)


def test_run_directory_contents(first_run):
    run_dir = first_run.run_dir
    for name in ("config.json", "metrics.csv", "summary.json", "checkpoint.msgpack", "learning_curve.png",
                 run_io.RESUME_FILE, "provenance.json"):
        assert (run_dir / name).is_file(), name
    config = json.loads((run_dir / "config.json").read_text())
    assert config["env"] == "inverted_pendulum" and config["beta"] == 0.5
    rows = run_io.read_metrics_csv(run_dir / "metrics.csv")
    assert [r["env_steps"] for r in rows] == [1000, 2000, 3000]
    assert all(np.isfinite(list(r.values())).all() for r in rows)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["env_steps"] == TINY.total_steps
    assert summary["updates"] == TINY.total_steps - TINY.start_steps + TINY.num_envs  # UTD 1
    assert 0 < summary["eval_fraction"] < 1
    (segment,) = json.loads((run_dir / "provenance.json").read_text())["segments"]
    assert segment["first_transition"] == 0 and segment["last_transition"] == TINY.total_steps
    assert segment["commit"] and segment["cpu"] and segment["cores"] >= 1 and segment["devices"]
    assert segment["python"] and all(segment["versions"][name] for name in ("jax", "mujoco", "flax", "numpy"))


def test_checkpoint_restores_the_final_train_state(setup, first_run):
    template = setup.agent.init(jax.random.key(0))
    restored = run_io.load_checkpoint(first_run.run_dir / "checkpoint.msgpack", template)
    assert isinstance(restored, TrainState)
    final = first_run.loop_state.train
    for a, b in zip(jax.tree_util.tree_leaves(restored), jax.tree_util.tree_leaves(final)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_same_seed_same_metrics_other_seed_differs(setup, compiled, first_run):
    again = runner.train(TINY, progress=False, setup=setup, compiled=compiled, write=False)
    assert without_timings(again.rows) == without_timings(first_run.rows)
    other = runner.train(dataclasses.replace(TINY, seed=1), progress=False, setup=setup, compiled=compiled,
                         write=False)
    assert without_timings(other.rows) != without_timings(first_run.rows)


def test_training_metrics_are_reported(first_run):
    row = first_run.rows[-1]
    for name in ("critic_loss", "mu", "sigma", "entropy", "alpha", "value_error", "value_error_start",
                 "train_return", "eval_return_std"):
        assert name in row and np.isfinite(row[name]), name
    assert row["sigma"] > 0 and row["alpha"] > 0
