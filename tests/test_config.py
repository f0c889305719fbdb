"""Presets: the paper's Table 5 by env name, under every name a task goes by, and Gymnasium's time limits."""

import dataclasses

import pytest

from stac_brax.config import Config

# The paper's Table 5 (target entropy, beta, dropout, TQC n_drop), typed in from the paper,
# with Gymnasium's registered time limits of those ids.
TABLE_5 = {
    "Ant-v4": (-4, 0.5, 0.01, 5, 1000),
    "BipedalWalker-v3": (-2, 0.5, 0.005, 3, 1600),
    "BipedalWalkerHardcore-v3": (-2, 0.0, 0.0, 1, 2000),
    "HalfCheetah-v4": (-3, 0.25, 0.0, 0, 1000),
    "Hopper-v4": (-1, 0.5, 0.005, 5, 1000),
    "Humanoid-v4": (-8, 1.0, 0.01, 12, 1000),
    "InvertedDoublePendulum-v4": (-1, 1.0, 0.01, 3, 1000),
    "Walker2d-v4": (-3, 0.5, 0.0, 5, 1000),
}
NAMES = {  # the names this project runs each task under
    "Ant-v4": ("ant", "gym:Ant-v4", "brax:ant", "ant_fast"),
    "BipedalWalker-v3": ("BipedalWalker-v3", "gym:BipedalWalker-v3"),
    "BipedalWalkerHardcore-v3": ("BipedalWalkerHardcore-v3", "gym:BipedalWalkerHardcore-v3"),
    "HalfCheetah-v4": ("halfcheetah", "gym:HalfCheetah-v4", "brax:halfcheetah"),
    "Hopper-v4": ("hopper", "gym:Hopper-v4", "brax:hopper", "hopper_fast"),
    "Humanoid-v4": ("humanoid", "gym:Humanoid-v4", "brax:humanoid", "humanoid_fast"),
    "InvertedDoublePendulum-v4": ("inverted_double_pendulum", "gym:InvertedDoublePendulum-v4",
                                  "brax:inverted_double_pendulum"),
    "Walker2d-v4": ("walker2d", "gym:Walker2d-v4", "brax:walker2d"),
}


def _resolved(env, algo="stac", **kw):
    return Config(env=env, algo=algo, **kw).resolved(action_size=3)


@pytest.mark.parametrize("gym_id", sorted(TABLE_5))
def test_every_name_of_a_paper_task_gets_its_table_5_row(gym_id):
    entropy, beta, dropout, n_drop, limit = TABLE_5[gym_id]
    for name in NAMES[gym_id]:
        cfg = _resolved(name)
        got = (cfg.target_entropy, cfg.beta, cfg.dropout, _resolved(name, "tqc").quantile_drop, cfg.episode_length)
        assert got == (entropy, beta, dropout, n_drop, limit), name
        assert cfg.total_steps == (50_000 if gym_id.startswith("InvertedDouble") else 300_000), name


def test_flags_given_win_over_the_preset():
    cfg = _resolved("hopper", beta=0.0, dropout=0.02, target_entropy=-2.5, episode_length=300, total_steps=20_000)
    assert (cfg.beta, cfg.dropout, cfg.target_entropy, cfg.episode_length, cfg.total_steps) == (
        0.0, 0.02, -2.5, 300, 20_000)
    # Baselines keep the env's target entropy but take their own dropout (DroQ 0.01, others 0).
    assert (_resolved("hopper", "sac").dropout, _resolved("hopper", "droq").dropout) == (0.0, 0.01)
    assert _resolved("hopper", "sac").target_entropy == -1.0


def test_envs_outside_the_paper_use_defaults_and_gymnasiums_own_limit():
    cfg = _resolved("inverted_pendulum")
    assert (cfg.target_entropy, cfg.beta, cfg.dropout, cfg.episode_length, cfg.total_steps) == (
        -3.0, 0.5, 0.01, 1000, 300_000)
    assert _resolved("gym:Pendulum-v1").episode_length == 200  # Gymnasium registers Pendulum-v1 with 200
    assert _resolved("gym:NoSuchEnv-v0").episode_length == 1000  # refused by name later, when the env is built
    # Resolving twice changes nothing.
    cfg = _resolved("BipedalWalker-v3")
    assert dataclasses.replace(cfg).resolved(3) == cfg


def test_each_fields_kind_is_written_once_beside_its_option_and_read_by_every_user():
    import dataclasses as dc

    from stac_brax import compiling, config, run_stats, runner, sweep

    kinds = {f.name: f.metadata["kind"] for f in dc.fields(config.Config)}
    assert set(kinds.values()) <= set(config.FIELD_KINDS)
    assert set(runner.HOST_SIDE_FIELDS) == {"seed", "eval_every", "checkpoint_every", "out", "tensorboard",
                                            "wandb_project", "workers"}
    assert set(compiling.PROGRAM_NEUTRAL_FIELDS) == set(runner.HOST_SIDE_FIELDS) | {
        "beta", "beta_auto_start", "gamma", "polyak", "target_entropy", "critic_lr", "actor_lr", "alpha_lr"}
    # A sweep varies traced values only (STAC's dropout rate is traced in its networks).
    assert all(kinds[name] == "traced" or name == "dropout" for name in sweep.SWEEPABLE)
    assert sweep.SWEEPABLE["beta"] == ("stac",) and sweep.SWEEPABLE["critic_lr"] == config.ALGORITHMS
    assert run_stats._NOT_SETTINGS >= {"seed", "seeds", "sweep", "out", "checkpoint_every", "chunk_steps", "workers"}
    assert not run_stats._NOT_SETTINGS & {"beta", "dropout", "eval_every", "total_steps"}
    assert config.BETA_RULE_OPTIONS == {"auto": ("beta_auto_start", "beta_auto_rate", "beta_auto_down",
                                                 "beta_auto_max", "beta_auto_window"),
                                        "bandit": ("beta_bandit_arms",)}
