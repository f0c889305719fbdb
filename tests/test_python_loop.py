"""The per-step Python-loop reference trainer against the fused loop, and the wall-clock benchmark's pieces.

Both loops consume the same keys, so from the same LoopState a chunk of one
equals a chunk of the other up to float rounding (XLA fuses the MJX step
differently inside a scan: ~1e-7 per step). Over a whole run those rounding
differences grow (the env is unstable and Adam's first steps are sign-like),
so whole runs are compared in structure and update counts, chunks in values.
"""

import dataclasses
import importlib.util
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stac_brax import python_loop, run_io, runner
from stac_brax.config import ConfigError

from tests.conftest import TINY, without_timings

REPO = Path(__file__).resolve().parents[1]
PYTHON = dataclasses.replace(TINY, loop="python")


@pytest.fixture(scope="module")
def programs(tiny_setup, tiny_compiled):
    return python_loop.compile_programs(tiny_setup, evaluate=tiny_compiled.evaluate)


@pytest.fixture(scope="module")
def python_run(tiny_setup, programs, tmp_path_factory):
    out = tmp_path_factory.mktemp("python_loop") / "tiny"
    return runner.train(PYTHON, out=str(out), progress=False, setup=tiny_setup, compiled=programs)


def _copy(tree):
    return jax.tree_util.tree_map(jnp.copy, tree)  # both chunks donate their argument


def _host_leaves(tree):
    unkey = lambda x: jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(jax.tree_util.tree_map(unkey, tree))]


def _assert_states_close(a, b, atol):
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    np.testing.assert_array_equal(jax.random.key_data(a.key), jax.random.key_data(b.key))
    assert int(a.env_steps) == int(b.env_steps)
    for x, y in zip(_host_leaves(a), _host_leaves(b)):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=atol)


def _both_chunks(compiled, programs, cfg, ls):
    fused, fused_metrics = compiled.chunk(_copy(ls))
    python, python_metrics = python_loop.run_chunk(programs, cfg, _copy(ls))
    return fused, jax.device_get(fused_metrics), python, jax.device_get(python_metrics)


@pytest.mark.slow  # compiles its own programs for a minute on 2 cores: `pytest -m slow`
def test_chunks_equal_the_fused_chunk(tiny_setup, tiny_compiled, programs):
    cfg = tiny_setup.cfg
    ls = programs.init(jax.random.key(3), tiny_setup.agent.hparams)

    # Warm-up (random actions, no updates): 50 vector steps from fresh envs.
    fused, fm, python, pm = _both_chunks(tiny_compiled, programs, cfg, ls)
    _assert_states_close(fused, python, atol=1e-4)
    assert int(python.env_steps) == cfg.steps_per_chunk * cfg.num_envs
    assert fm["updates"] == pm["updates"] == 0 and fm["episodes"] == pm["episodes"] > 0
    for name in fm:
        np.testing.assert_allclose(pm[name], fm[name], rtol=1e-5, err_msg=name)

    # With updates: a filled buffer, 5 vector steps before total_steps (both loops stop there).
    ls, _ = tiny_compiled.chunk(_copy(fused))
    ls = ls.replace(env_steps=jnp.asarray(cfg.total_steps - 5 * cfg.num_envs, jnp.int32))
    fused, fm, python, pm = _both_chunks(tiny_compiled, programs, cfg, ls)
    _assert_states_close(fused, python, atol=1e-4)
    assert int(python.env_steps) == cfg.total_steps
    assert fm["updates"] == pm["updates"] == 5 * cfg.num_envs * cfg.utd
    assert int(python.train.num_updates) == int(ls.train.num_updates) + 5 * cfg.num_envs
    for name in fm:
        np.testing.assert_allclose(pm[name], fm[name], rtol=1e-4, atol=1e-5, err_msg=name)

    # Without the per-part waits: the same calls, so exactly the same result, and no split.
    timings = python_loop.new_timings()
    untimed, um = python_loop.run_chunk(programs._replace(timed=False), cfg, _copy(ls), timings)
    for x, y in zip(_host_leaves((untimed, um)), _host_leaves((python, pm))):
        np.testing.assert_array_equal(x, y)
    assert set(timings.values()) == {0.0}


@pytest.mark.slow  # compiles its own programs for a minute on 2 cores: `pytest -m slow`
def test_run_matches_the_fused_run_in_structure(python_run, tiny_run):
    fused_rows, python_rows = without_timings(tiny_run.rows), without_timings(python_run.rows)
    assert [list(r) for r in python_rows] == [list(r) for r in fused_rows]
    assert list(python_run.rows[0]) == list(tiny_run.rows[0])  # same metrics.csv columns, timings included
    for f, p in zip(fused_rows, python_rows):
        assert p["env_steps"] == f["env_steps"] and p["updates"] == f["updates"]
    assert python_run.summary["updates"] == tiny_run.summary["updates"] > 0
    assert all(math.isfinite(v) for r in python_rows for v in r.values())
    assert python_run.rows[-1]["eval_return"] > 0


@pytest.mark.slow  # compiles its own programs for a minute on 2 cores: `pytest -m slow`
def test_run_directory(python_run, tiny_run, tiny_setup):
    run_dir = python_run.run_dir
    for name in ("config.json", "metrics.csv", "summary.json", "checkpoint.msgpack", "learning_curve.png"):
        assert (run_dir / name).is_file(), name
    config = json.loads((run_dir / "config.json").read_text())
    fused_config = json.loads((tiny_run.run_dir / "config.json").read_text())
    assert config.pop("loop") == "python" and fused_config.pop("loop") == "fused"
    assert config == fused_config
    stored = run_io.read_metrics_csv(run_dir / "metrics.csv")
    assert [list(r) for r in stored] == [list(r) for r in python_run.rows]
    np.testing.assert_allclose([list(r.values()) for r in stored], [list(r.values()) for r in python_run.rows],
                               rtol=1e-6)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["loop"] == "python" and summary["env_steps"] == TINY.total_steps
    split = sum(summary[f"{part}_seconds"] for part in python_loop.TIMED_PARTS) + summary["overhead_seconds"]
    assert abs(split - summary["train_seconds"]) < 0.05 and summary["update_seconds"] > 0
    assert summary["env_steps_per_second"] > 0 and summary["compile_seconds"] > 0
    restored = run_io.load_checkpoint(run_dir / "checkpoint.msgpack", tiny_setup.agent.init(jax.random.key(0)))
    for a, b in zip(jax.tree_util.tree_leaves(restored), jax.tree_util.tree_leaves(python_run.loop_state.train)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow  # compiles its own programs for a minute on 2 cores: `pytest -m slow`
def test_resume_continues_the_python_loop_exactly(python_run, tiny_setup, programs, tmp_path):
    """The one driver checkpoints the python loop too: a run stopped after its first
    evaluation and resumed writes the uninterrupted run's rows."""
    out = tmp_path / "run"
    short = dataclasses.replace(PYTHON, total_steps=TINY.eval_every)
    runner.train(short, out=str(out), progress=False, setup=tiny_setup, compiled=programs)
    # What an interrupted run leaves: its config says the full length, its checkpoint the first eval.
    (out / "config.json").write_text(json.dumps({**json.loads((out / "config.json").read_text()),
                                                 "total_steps": TINY.total_steps}))
    resumed = runner.train(PYTHON, resume=str(out), progress=False, setup=tiny_setup, compiled=programs)
    assert without_timings(resumed.rows) == without_timings(python_run.rows)


def test_refuses_what_only_the_fused_loop_does(tmp_path):
    with pytest.raises(ConfigError, match="--seeds"):
        runner.train(dataclasses.replace(PYTHON, seeds=2), out=str(tmp_path / "b"))
    assert not (tmp_path / "b").exists()


@pytest.mark.slow  # compiles its own programs for a minute on 2 cores: `pytest -m slow`
def test_benchmark_pieces(python_run, tiny_run, programs):
    spec = importlib.util.spec_from_file_location("wallclock", REPO / "benchmarks" / "wallclock.py")
    wallclock = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(wallclock)
    assert wallclock.matmul_rate(32, calls=3, repeats=2) > 0
    flops = wallclock.flops_of(programs.update)
    assert flops > 2 * TINY.batch_size * 32 * 32  # at least one hidden layer's matmul
    m = dict(cfg=TINY, fused=tiny_run.summary, python=python_run.summary, flops=flops,
             env_step_s=1e-4, update_s=1e-3, vector_steps=TINY.total_steps // TINY.num_envs)
    rows = wallclock.rows_of(m, rate256=100.0, rate1024=100.0)
    assert [r["loop"] for r in rows] == ["fused", "python"] and rows[1]["ratio"].endswith("x")
    table = wallclock.markdown_table(rows)
    assert table.count("\n") == 3 and "env-steps/s" in table
