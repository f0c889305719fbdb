"""Seeds and sweeps as one vmapped program: the grid, its checks, equality with
single runs, the batch's run directory, resume, and the report over it."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from stac_brax.algos import make_agent
from stac_brax import distributed, memory, replay_buffer, report, run_io, runner, sweep
from stac_brax.config import ConfigError
from tests.conftest import TINY, snapshot_checkpoint, without_timings

# Section 6.1's pessimism x dropout grid at TINY sizes: 4 runs, the second is
# TINY itself. The sweep notebook's small setting is this same program, so the
# two share one compilation through the persistent cache.
BATCH = dataclasses.replace(TINY, sweep=("beta=0.5,1", "dropout=0,0.01"))
LABELS = ["beta0.5_dropout0_seed0", "beta0.5_dropout0.01_seed0", "beta1_dropout0_seed0", "beta1_dropout0.01_seed0"]


@pytest.fixture(scope="module")
def batch_setup():
    return runner.prepare(BATCH)


@pytest.fixture(scope="module")
def batch_compiled(batch_setup):
    return runner.compile_run(batch_setup)


@pytest.fixture(scope="module")
def batch_run(batch_setup, batch_compiled, tmp_path_factory):
    out = tmp_path_factory.mktemp("batch") / "sweep"
    return runner.train(BATCH, out=str(out), progress=False, setup=batch_setup, compiled=batch_compiled)


# -- the grid ---------------------------------------------------------------------

def test_runs_are_settings_major_with_seed_offsets_and_labels():
    cfg = dataclasses.replace(TINY, seed=3, seeds=2, sweep=("beta=0,0.5", "dropout=0.01"))
    specs = sweep.runs(cfg)
    assert [s.label for s in specs] == ["beta0_dropout0.01_seed3", "beta0_dropout0.01_seed4",
                                        "beta0.5_dropout0.01_seed3", "beta0.5_dropout0.01_seed4"]
    assert [s.index for s in specs] == [0, 1, 2, 3]
    one = specs[2].config(cfg)
    assert (one.seed, one.seeds, one.sweep, one.beta, one.dropout) == (3, 1, (), 0.5, 0.01)
    assert sweep.num_runs(cfg) == 4


@pytest.mark.parametrize("spec, message", [
    ("beta", "expects NAME=V1,V2"),
    ("lr=0.1", "not sweepable"),
    ("beta=a,b", "must be numbers"),
    ("beta=1,1", "repeated value"),
    ("dropout=0,1.5", "--dropout must be in [0, 1)"),
    ("beta=-1", "--beta must be a finite number >= 0"),
])
def test_bad_sweeps_fail_in_one_line(spec, message):
    with pytest.raises(ConfigError) as err:
        sweep.runs(dataclasses.replace(TINY, sweep=(spec,)))
    assert message in str(err.value) and "\n" not in str(err.value)


def test_a_field_swept_twice_or_outside_its_algorithm_is_refused():
    with pytest.raises(ConfigError, match="given twice"):
        sweep.runs(dataclasses.replace(TINY, sweep=("beta=0", "beta=1")))
    with pytest.raises(ConfigError, match="applies to stac only"):
        sweep.runs(dataclasses.replace(TINY, algo="sac", sweep=("beta=0,1",)))


def test_stacked_hparams_carry_each_runs_values(batch_setup):
    specs = sweep.runs(batch_setup.cfg)
    hp = sweep.stacked_hparams(batch_setup.agent.hparams, specs)
    np.testing.assert_allclose(np.asarray(hp.dropout), [0.0, 0.01, 0.0, 0.01])
    np.testing.assert_allclose(np.asarray(hp.beta), [0.5, 0.5, 1.0, 1.0])
    np.testing.assert_allclose(np.asarray(hp.gamma), [TINY.gamma] * 4)
    # Unswept, a nonzero rate is traced too (one compiled program for any rate); 0 draws no mask.
    np.testing.assert_allclose(np.asarray(batch_setup.agent.hparams.dropout), TINY.dropout)
    agent = make_agent(dataclasses.replace(batch_setup.cfg, dropout=0.0, sweep=()), 4, 1)
    assert agent.hparams.dropout is None


def test_a_batch_too_big_for_memory_is_refused_with_what_it_needs(monkeypatch):
    monkeypatch.setattr(memory, "available_memory_bytes", lambda: 2**30)
    cfg = dataclasses.replace(TINY, seeds=10, sweep=("beta=0,0.25,0.5,1",), buffer_size=1_000_000,
                              total_steps=1_000_000)
    with pytest.raises(ConfigError, match=r"40 runs .* need [0-9.]+ GiB .* only 1.00 GiB is free"):
        runner.prepare(cfg)


# -- the vmapped program ------------------------------------------------------------

@pytest.mark.slow  # compiles its own programs for a minute on 2 cores: `pytest -m slow`
def test_each_run_of_a_batch_replays_the_single_run_with_its_seed_and_values(batch_setup, batch_compiled,
                                                                             tiny_setup, tiny_compiled):
    specs = sweep.runs(batch_setup.cfg)
    keys = sweep.run_keys(specs)
    k_init, _ = jax.vmap(jax.random.split, out_axes=1)(keys)
    batch = batch_compiled.init(k_init, sweep.stacked_hparams(batch_setup.agent.hparams, specs))
    single = tiny_compiled.init(jax.random.split(jax.random.key(TINY.seed))[0], tiny_setup.agent.hparams)

    def run_1(tree):
        return jax.tree_util.tree_map(lambda x: x[1], tree)

    # Warm-up chunks (random actions, no update) are bit-identical to the single run.
    steps_per_chunk = TINY.steps_per_chunk * TINY.num_envs
    for _ in range(TINY.start_steps // steps_per_chunk):
        batch, _ = batch_compiled.chunk(batch)
        single, _ = tiny_compiled.chunk(single)
    for a, b in zip(jax.tree_util.tree_leaves(jax.random.key_data(run_1(batch.key))),
                    jax.tree_util.tree_leaves(jax.random.key_data(single.key))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(jax.tree_util.tree_leaves((run_1(batch.buffer), run_1(batch.env_state).obs)),
                    jax.tree_util.tree_leaves((single.buffer, single.env_state.obs))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # One update from there, vmapped over the runs with their traced (beta, dropout),
    # matches the single run's update with static values to float rounding.
    agent = tiny_setup.agent
    sample_key, update_key = jax.random.split(jax.random.key(7))
    transitions = replay_buffer.sample(single.buffer, sample_key, TINY.batch_size)
    runs = len(specs)
    stacked = jax.tree_util.tree_map(lambda x: np.stack([x] * runs), (transitions, single.train))
    batched_train, batched_metrics = jax.jit(jax.vmap(batch_setup.agent.update, in_axes=(0, 0, None, 0)))(
        stacked[1], stacked[0], update_key, batch.hparams)
    single_train, single_metrics = jax.jit(agent.update)(single.train, transitions, update_key, agent.hparams)
    for a, b in zip(jax.tree_util.tree_leaves(run_1(batched_train)), jax.tree_util.tree_leaves(single_train)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    # ... and the other settings really change it: beta enters the policy loss, dropout the critic's.
    np.testing.assert_allclose(np.asarray(batched_metrics["actor_loss"][1]), np.asarray(single_metrics["actor_loss"]),
                               rtol=1e-5)
    assert abs(float(batched_metrics["actor_loss"][3]) - float(single_metrics["actor_loss"])) > 1e-3  # beta 1
    assert abs(float(batched_metrics["critic_loss"][0]) - float(single_metrics["critic_loss"])) > 1e-4  # dropout 0


@pytest.mark.slow  # compiles its own programs for a minute on 2 cores: `pytest -m slow`
def test_batch_directory_holds_one_ordinary_run_directory_per_run(batch_run):
    out = batch_run.run_dir
    assert json.loads((out / "config.json").read_text())["sweep"] == ["beta=0.5,1", "dropout=0,0.01"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"] == 4 and summary["diverged"] == []
    assert [s["label"] for s in summary["per_run"]] == LABELS
    assert (out / "learning_curves.png").stat().st_size > 0
    for label, beta, dropout in zip(LABELS, (0.5, 0.5, 1.0, 1.0), (0.0, 0.01, 0.0, 0.01)):
        run = out / label
        cfg = run_io.load_config(run)
        assert (cfg.beta, cfg.dropout, cfg.seeds, cfg.sweep) == (beta, dropout, 1, ())
        rows = run_io.read_metrics_csv(run / "metrics.csv")
        assert [r["env_steps"] for r in rows] == [1000, 2000, 3000]
        assert (run / "checkpoint.msgpack").is_file() and (run / "learning_curve.png").is_file()
        assert json.loads((run / "summary.json").read_text())["dropout"] == dropout
    assert len(batch_run.rows) == 4 and batch_run.rows[1][-1]["updates"] > 0


@pytest.mark.slow  # compiles its own programs for a minute on 2 cores: `pytest -m slow`
def test_a_batch_resumes_to_the_uninterrupted_result(batch_setup, batch_compiled, batch_run, tmp_path):
    snapshot = tmp_path / "interrupted"
    with snapshot_checkpoint(2000, snapshot):
        full = runner.train(BATCH, out=str(tmp_path / "full"), progress=False, setup=batch_setup,
                            compiled=batch_compiled)
    resumed = runner.train(BATCH, progress=False, setup=batch_setup, compiled=batch_compiled, resume=str(snapshot))
    for a, b in zip(resumed.rows, full.rows):
        assert without_timings(a) == without_timings(b)
    assert [r["env_steps"] for r in run_io.read_metrics_csv(snapshot / LABELS[0] / "metrics.csv")] == [
        1000, 2000, 3000]


@pytest.mark.slow  # compiles its own programs for a minute on 2 cores: `pytest -m slow`
def test_report_tables_and_figures_over_a_batch_and_a_single_run(batch_run, tiny_run, tmp_path):
    out = tmp_path / "report"
    written = report.write_report([batch_run.run_dir, tiny_run.run_dir], out)
    names = {p.name for p in written}
    assert {"table1_final_return.md", "table1_final_return.csv", "table2_mean_return.md",
            "returns_inverted_pendulum.png", "value_error_inverted_pendulum.png"} <= names
    table = (out / "table1_final_return.csv").read_text().splitlines()
    assert table[0] == "env,setting,mean,std,seeds"
    rows = {line.split(",")[1]: line.split(",") for line in table[1:]}
    # The single TINY run has the batch's second setting: one cell of n = 2 runs.
    assert set(rows) == {"STAC beta=0.5 dropout=0", "STAC beta=0.5 dropout=0.01", "STAC beta=1 dropout=0",
                         "STAC beta=1 dropout=0.01"}
    tiny_cell = rows["STAC beta=0.5 dropout=0.01"]
    finals = [batch_run.rows[1][-1]["eval_return"], tiny_run.rows[-1]["eval_return"]]
    assert float(tiny_cell[2]) == pytest.approx(np.mean(finals), abs=1e-3)
    assert float(tiny_cell[3]) == pytest.approx(np.std(finals), abs=1e-3)
    assert tiny_cell[4] == "2" and rows["STAC beta=1 dropout=0"][4] == "1"
    average = (out / "table2_mean_return.csv").read_text()
    mean_0 = np.mean([r["eval_return"] for r in batch_run.rows[0]])
    assert f"{mean_0:.4f}" in average
    assert "Table 1" in (out / "table1_final_return.md").read_text()


def test_report_cli_refuses_a_directory_without_runs(tmp_path, capsys):
    assert report.main([str(tmp_path)]) == 2
    assert "holds no run directory" in capsys.readouterr().err
