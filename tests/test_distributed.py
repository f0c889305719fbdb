"""The run axis of a batch split over devices and processes (stac_brax.distributed).

The sharded training runs in a subprocess with two CPU host devices
(``--xla_force_host_platform_device_count=2`` must be set before jax starts),
and then as two train.py processes of one CPU device each,
joined by jax.distributed on localhost (what one command per host does on
several hosts); the unit tests of the mesh and the memory check run here on
one device.
"""

import dataclasses
import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stac_brax import distributed, memory, run_io, runner, sweep
from stac_brax.config import Config, ConfigError
from stac_brax.loop import LoopState
from tests.conftest import TINY

REPO = Path(__file__).resolve().parent.parent

# Sharded and unsharded batches are not bit-identical: each device runs a vmapped
# batch of 1 run where the unsharded program runs 2, and XLA's CPU kernels round
# differently with the batch size (as single vs batched runs do, README). Keys,
# counters and buffer indices stay identical; floats may start apart by rounding
# (on MJX's inverted pendulum, 2 CPU host devices, jax 0.10.2: <= 3.1e-5 absolute
# over the 400-step warm-up, in the env states; on Brax's trivial ``fast`` env,
# which these tests train: 0), and once the policy acts, training can amplify it
# chaotically (an episode ending a step earlier changes what is stored): first row
# (600 steps, ~100 updates) update metrics within 7.1e-4 relative on the pendulum,
# 1.5e-6 on ``fast``. The bounds below hold for either.
WARMUP_ATOL = 1e-3
FIRST_ROW_RTOL = 1e-2
UPDATE_METRICS = ("critic_loss", "actor_loss", "alpha_loss", "td_target", "mu", "entropy")


# -- in-process unit tests (one device) -------------------------------------------------

@pytest.mark.parametrize("runs, devices, used", [
    (4, 2, 2), (5, 2, 1), (3, 2, 1), (6, 4, 3), (12, 8, 6), (8, 8, 8), (2, 8, 2), (1, 4, 1), (7, 1, 1)])
def test_the_run_axis_uses_the_most_devices_that_divide_it(runs, devices, used):
    assert distributed.devices_for(runs, devices) == used


@pytest.mark.parametrize("runs, devices, processes, used", [
    (2, 2, 2, 2), (4, 4, 2, 4), (2, 4, 2, 2), (6, 4, 2, 2), (3, 2, 2, 1), (3, 6, 3, 3), (5, 4, 2, 1)])
def test_with_several_processes_every_process_holds_as_many_of_the_devices(runs, devices, processes, used):
    assert distributed.devices_for(runs, devices, processes) == used


def test_a_mesh_over_several_processes_takes_as_many_devices_from_each():
    from types import SimpleNamespace

    devices = [SimpleNamespace(id=i, process_index=i // 2) for i in range(6)]  # 3 processes of 2 devices
    assert [d.id for d in distributed._mesh_devices(devices, 3)] == [0, 2, 4]
    assert [d.id for d in distributed._mesh_devices(devices, 6)] == [0, 1, 2, 3, 4, 5]


def test_one_device_gives_no_mesh_and_no_note(capsys):
    assert distributed.run_mesh(4, jax.devices()[:1]) == (None, 1)
    assert capsys.readouterr().err == ""


def test_loop_state_shardings_split_every_leaf_but_the_step_counter():
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()[:1]), (distributed.AXIS,))
    state = LoopState(env_state={"obs": jnp.zeros((2, 4, 3))}, buffer=jnp.zeros((2, 10)), train=(jnp.zeros(2),),
                      hparams={"beta": jnp.zeros(2), "dropout": None}, key=jax.random.split(jax.random.key(0), 2),
                      env_steps=jnp.zeros((), jnp.int32))
    shardings = distributed.state_shardings(mesh, state)
    assert shardings.env_steps.spec == jax.sharding.PartitionSpec()
    specs = [s.spec for s in jax.tree_util.tree_leaves(shardings.replace(env_steps=None))]
    assert specs == [jax.sharding.PartitionSpec("runs")] * 5
    assert shardings.hparams["dropout"] is None


def test_a_batch_too_big_for_each_device_is_refused_with_what_it_needs(monkeypatch):
    monkeypatch.setattr(memory, "available_memory_bytes", lambda: 2**30)
    with pytest.raises(ConfigError, match=r"8 runs over 1 device \(cpu\): each device holds 8 runs and needs "
                                          r"2.00 GiB .* only 1.00 GiB is free per device"):
        memory.check_device_memory(2**28, 8, jax.devices()[:1])
    memory.check_device_memory(2**24, 8, jax.devices()[:1])  # 128 MiB of 1 GiB: fits


def test_one_process_is_the_lead_and_sees_its_arrays_as_they_are(monkeypatch):
    for name in (distributed.COORDINATOR_ENV, distributed.AUTO_ENV):
        monkeypatch.delenv(name, raising=False)
    assert distributed.maybe_initialize() is False
    assert distributed.is_lead()
    tree = {"a": jnp.arange(3)}
    assert distributed.host_view(tree) is tree
    distributed.barrier("one-process")  # no-op
    distributed.on_lead(lambda: None)
    with pytest.raises(ConfigError, match="refused"):
        distributed.on_lead(lambda: (_ for _ in ()).throw(ConfigError("refused")))


# -- two CPU host devices, in a subprocess -----------------------------------------------

SCRIPT = textwrap.dedent("""
    import dataclasses, json, sys
    import jax
    import jax.numpy as jnp
    import numpy as np
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    from stac_brax import distributed, runner, sweep
    from tests.test_distributed import BATCH as cfg

    assert len(jax.devices()) == 2, jax.devices()
    setup = runner.prepare(cfg)
    sharded = runner.compile_run(setup)
    # The sharded batch, its resume file copied at 1000 steps, then resumed from the copy.
    from pathlib import Path
    from tests.conftest import snapshot_checkpoint
    with snapshot_checkpoint(1000, Path(sys.argv[1] + "-at1000")):
        a = runner.train(cfg, out=sys.argv[1], setup=setup, compiled=sharded, progress=False)
    resumed = runner.train(cfg, setup=setup, compiled=sharded, progress=False, resume=sys.argv[1] + "-at1000")
    leaves = jax.tree_util.tree_leaves(a.loop_state.replace(env_steps=None))
    plain = runner.compile_run(setup, devices=jax.devices()[:1])
    b = runner.train(cfg, setup=setup, compiled=plain, progress=False, write=False)
    # The loop state through the warm-up (random actions, no updates), sharded vs unsharded.
    specs = sweep.runs(setup.cfg)
    k_init, _ = jax.vmap(jax.random.split, out_axes=1)(sweep.run_keys(specs))
    hp = sweep.stacked_hparams(setup.agent.hparams, specs)
    sa, sb = sharded.init(k_init, hp), plain.init(k_init, hp)
    for _ in range(2):  # 400 of the 500 warm-up transitions
        (sa, _), (sb, _) = sharded.chunk(sa), plain.chunk(sb)
    keys_equal = bool(np.array_equal(jax.random.key_data(sa.key), jax.random.key_data(sb.key)))
    floats = [(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree_util.tree_leaves(sa), jax.tree_util.tree_leaves(sb))
              if jnp.issubdtype(x.dtype, jnp.floating) and x.size]
    warmup_diff = max(float(np.max(np.abs(x - y))) for x, y in floats)
    ints_equal = all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in
                     zip(jax.tree_util.tree_leaves(sa), jax.tree_util.tree_leaves(sb))
                     if jnp.issubdtype(x.dtype, jnp.integer))
    out = {
        "warmup": [keys_equal, ints_equal, warmup_diff],
        "devices": [sharded.devices, plain.devices],
        "leaf_device_counts": sorted({len(x.sharding.device_set) for x in leaves}),
        "leaf_specs": sorted({(x.sharding.spec[0],) + tuple(set(x.sharding.spec[1:])) for x in leaves}),
        "leaves": len(leaves),
        "env_steps_devices": len(a.loop_state.env_steps.sharding.device_set),
        "env_steps_replicated": a.loop_state.env_steps.sharding.is_fully_replicated,
        "rows": [a.rows, b.rows],
        "resumed_rows": resumed.rows,
        "summary_devices": a.summary.get("devices"),
        "config": setup.cfg.to_dict(),
    }
    # One run (seed 0, the batch's first) with its 4 envs split over the 2 devices (--shard_envs).
    ecfg = dataclasses.replace(cfg, seeds=1, shard_envs=True)
    esetup = runner.prepare(ecfg)
    env_sharded = runner.compile_run(esetup)
    e = runner.train(ecfg, setup=esetup, compiled=env_sharded, progress=False, write=False)
    k_one, _ = jax.random.split(jax.random.key(0))
    se = env_sharded.init(k_one, esetup.agent.hparams)
    for _ in range(2):  # the warm-up again, against run 0 of the unsharded batch
        se, _ = env_sharded.chunk(se)
    data = lambda x: np.asarray(jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
    pairs = [(data(x), data(y)[0] if y.ndim == x.ndim + 1 else data(y)) for x, y in
             zip(jax.tree_util.tree_leaves(se), jax.tree_util.tree_leaves(sb))]
    out["env_sharded"] = {
        "devices": env_sharded.devices,
        "env_specs": sorted({(x.sharding.spec[0], all(a is None for a in x.sharding.spec[1:]))
                             for x in jax.tree_util.tree_leaves(e.loop_state.env_state)}),
        "rest_replicated": all(x.sharding.is_fully_replicated for x in
                               jax.tree_util.tree_leaves(e.loop_state.replace(env_state=None))),
        "rows": e.rows,
        "warmup": [bool(np.array_equal(jax.random.key_data(se.key), jax.random.key_data(sb.key)[0])),
                   all(np.array_equal(x, y) for x, y in pairs if np.issubdtype(x.dtype, np.integer)),
                   max(float(np.max(np.abs(x - y))) for x, y in pairs if np.issubdtype(x.dtype, np.floating) and x.size)],
    }
    # 3 runs on 2 devices: compile_run's mesh (the fallback is then the unsharded program above).
    print("three-runs:", file=sys.stderr, flush=True)
    out["three_devices"] = distributed.run_mesh(3)[1]
    print(json.dumps(out))
""")


# The batch SCRIPT trains, and the two processes as train.py flags (the fields that differ
# from Config's defaults). On Brax's trivial ``fast`` env: what is tested here is the layout
# over devices and processes, not the physics, and without physics its programs compile in
# a fraction of the time of MJX's inverted pendulum (docs/performance.md, "Test-suite
# compile time").
BATCH = dataclasses.replace(TINY, env="fast", seeds=2, hidden=(16, 16), total_steps=1500, eval_every=500)


def _cli_flags(cfg: Config) -> list:
    flags = []
    for f in dataclasses.fields(Config):
        value = getattr(cfg, f.name)
        if value == f.default:
            continue
        if f.name == "hidden":
            flags += ["--hidden", ",".join(map(str, value))]
        elif isinstance(value, bool):
            flags.append(f"--{f.name}" if value else f"--no-{f.name}")
        else:
            assert f.name != "sweep", "no sweep in BATCH"
            flags += [f"--{f.name}", str(value)]
    return flags


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _processes(tmp: Path, name: str, args: list, env: dict):
    """Two train.py processes joined by jax.distributed on localhost, each with one CPU device
    and its own working directory (``tmp/name/host0``, ``host1``), as on two hosts."""
    port, procs = _free_port(), []
    for i in range(2):
        cwd = tmp / name / f"host{i}"
        cwd.mkdir(parents=True, exist_ok=True)
        penv = dict(env, JAX_COORDINATOR_ADDRESS=f"localhost:{port}", JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(i))
        procs.append((cwd, subprocess.Popen([sys.executable, str(REPO / "train.py"), *args], cwd=cwd, env=penv,
                                            stdout=open(cwd.parent / f"host{i}.out", "w"),
                                            stderr=open(cwd.parent / f"host{i}.err", "w"))))
    return procs


@pytest.fixture(scope="module")
def launched(tmp_path_factory):
    """SCRIPT on 2 host devices (beside it, two processes refused an existing --out), then BATCH
    through train.py as two processes of one device each. Process 1 compiles every program: on
    CPU its persistent-cache keys differ from process 0's, the only process that writes entries
    (docs/distributed.md)."""
    tmp = tmp_path_factory.mktemp("distributed")
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1",
               PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    for name in (distributed.COORDINATOR_ENV, distributed.AUTO_ENV, "XLA_FLAGS"):
        env.pop(name, None)
    script = subprocess.Popen([sys.executable, "-c", SCRIPT, str(tmp / "batch")], cwd=tmp,
                              env=dict(env, XLA_FLAGS="--xla_force_host_platform_device_count=2"),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    (tmp / "refused" / "host0" / "batch").mkdir(parents=True)  # exists where process 0 writes: refused
    refused = _processes(tmp, "refused", [*_cli_flags(BATCH), "--out", "batch", "--no_progress"], env)
    stdout, stderr = script.communicate(timeout=900)
    codes = {"refused": [proc.wait(timeout=900) for _, proc in refused]}
    return {"script": (script.returncode, stdout, stderr), "codes": codes, "tmp": tmp, "env": env}


@pytest.fixture(scope="module")
def hosts(launched):
    """BATCH through train.py as two processes of one device each, after SCRIPT (side by side with
    it, on 2 cores, they were slower, not faster); their exit codes. Only the ``slow`` tests use it:
    process 1 compiles every program (60-100 s on 2 cores), which the 15-min suite cannot afford."""
    procs = _processes(launched["tmp"], "hosts", [*_cli_flags(BATCH), "--out", "batch", "--no_progress"],
                       launched["env"])
    return [proc.wait(timeout=900) for _, proc in procs]


@pytest.fixture(scope="module")
def two_devices(launched):
    code, stdout, stderr = launched["script"]
    assert code == 0, stderr[-4000:]
    return json.loads(stdout.strip().splitlines()[-1]), stderr, launched["tmp"] / "batch"


def _without_timings(rows):
    return [{k: v for k, v in r.items() if not k.endswith("_seconds")} for r in rows]


@pytest.mark.slow  # compiles its own programs for a minute on 2 cores: `pytest -m slow`
def test_a_two_run_batch_is_split_over_two_devices(two_devices):
    out, _, batch_dir = two_devices
    assert out["devices"] == [2, 1]
    assert out["leaf_device_counts"] == [2]
    assert all(spec[0] == "runs" and spec[1:] in ([], [None]) for spec in out["leaf_specs"]), out["leaf_specs"]
    assert out["leaves"] > 10
    assert out["env_steps_devices"] == 2 and out["env_steps_replicated"]
    assert out["summary_devices"] == 2
    summary = json.loads((batch_dir / "summary.json").read_text())
    assert summary["devices"] == 2 and summary["runs"] == 2
    assert (batch_dir / run_io.RESUME_FILE).is_file()
    for label in ("seed0", "seed1"):
        assert (batch_dir / label / "metrics.csv").is_file() and (batch_dir / label / "checkpoint.msgpack").is_file()


@pytest.mark.slow  # compiles its own programs for a minute on 2 cores: `pytest -m slow`
def test_the_sharded_batch_trains_as_the_unsharded_one(two_devices):
    out, _, _ = two_devices
    keys_equal, ints_equal, warmup_diff = out["warmup"]
    assert keys_equal and ints_equal  # same keys, counters and buffer indices
    assert warmup_diff < WARMUP_ATOL, warmup_diff  # env physics: batch-size rounding only
    sharded, plain = out["rows"]
    assert len(sharded) == len(plain) == 2
    for a_rows, b_rows in zip(sharded, plain):
        a_rows, b_rows = _without_timings(a_rows), _without_timings(b_rows)
        assert len(a_rows) == 3 and a_rows[-1]["env_steps"] == 1500 and a_rows[-1]["updates"] > 0
        assert [list(r) for r in a_rows] == [list(r) for r in b_rows]
        for a, b in zip(a_rows, b_rows):
            assert (a["env_steps"], a["updates"]) == (b["env_steps"], b["updates"])
            assert all(np.isfinite(list(a.values())))
        # The first row's update metrics (about 100 updates in) still agree closely.
        np.testing.assert_allclose([a_rows[0][k] for k in UPDATE_METRICS], [b_rows[0][k] for k in UPDATE_METRICS],
                                   rtol=FIRST_ROW_RTOL)
    assert sharded[0] != sharded[1]  # the two seeds really differ


@pytest.mark.slow  # compiles its own programs for a minute on 2 cores: `pytest -m slow`
def test_a_sharded_batch_resumes_to_the_uninterrupted_result(two_devices):
    out, _, _ = two_devices
    for resumed, full in zip(out["resumed_rows"], out["rows"][0]):
        assert _without_timings(resumed) == _without_timings(full)
        assert [r["env_steps"] for r in resumed][-1] == 1500


@pytest.mark.slow  # compiles its own programs for a minute on 2 cores: `pytest -m slow`
def test_shard_envs_splits_one_runs_env_batch_and_keeps_the_rest_whole(two_devices):
    out, _, _ = two_devices
    sharded = out["env_sharded"]
    assert sharded["devices"] == 2
    assert sharded["env_specs"] == [["envs", True]]  # every env-state leaf split along its env axis only
    assert sharded["rest_replicated"]  # buffer, networks, optimisers, key, counter: whole on each device


@pytest.mark.slow  # compiles its own programs for a minute on 2 cores: `pytest -m slow`
def test_shard_envs_trains_as_the_unsharded_run(two_devices):
    out, _, _ = two_devices
    keys_equal, ints_equal, warmup_diff = out["env_sharded"]["warmup"]
    assert keys_equal and ints_equal  # same keys, counters, buffer indices as run 0 of the unsharded batch
    assert warmup_diff < WARMUP_ATOL, warmup_diff  # env physics in blocks of 2 envs: rounding only
    rows, plain = _without_timings(out["env_sharded"]["rows"]), _without_timings(out["rows"][1][0])
    assert [(r["env_steps"], r["updates"]) for r in rows] == [(r["env_steps"], r["updates"]) for r in plain]
    assert all(np.isfinite(list(r.values())).all() for r in rows)
    np.testing.assert_allclose([rows[0][k] for k in UPDATE_METRICS], [plain[0][k] for k in UPDATE_METRICS],
                               rtol=FIRST_ROW_RTOL)


@pytest.mark.parametrize("changes, message", [
    ({"seeds": 2}, "--shard_envs splits one run's env batch over devices; a batch of runs"),
    ({"sweep": ("beta=0,0.5",)}, "--shard_envs splits one run's env batch"),
    ({"loop": "python"}, "--shard_envs needs --loop fused"),
])
def test_shard_envs_is_refused_where_it_does_not_apply(changes, message):
    with pytest.raises(ConfigError, match=message):
        runner.prepare(dataclasses.replace(TINY, shard_envs=True, **changes))


def test_an_env_batch_the_devices_do_not_divide_uses_fewer_devices_and_says_so(capsys):
    devices = jax.devices()[:1] * 2  # two entries: the divisor rule only looks at the count
    assert distributed.env_mesh(3, devices) == (None, 1)
    assert "--shard_envs: 3 envs over 2 devices: using 1 device (3 envs each)" in capsys.readouterr().err


@pytest.mark.slow  # compiles its own programs for a minute on 2 cores: `pytest -m slow`
def test_a_run_count_the_devices_do_not_divide_falls_back_and_says_so(two_devices):
    out, stderr, _ = two_devices
    assert out["three_devices"] == 1
    note = stderr.split("three-runs:")[1]
    assert "3 runs over 2 devices: using 1 device (3 runs each)" in note


# -- two processes (one CPU device each) joined by jax.distributed ------------------------

def _log(tmp: Path, name: str, i: int) -> str:
    return (tmp / name / f"host{i}.err").read_text()


@pytest.mark.slow
def test_two_processes_train_the_batch_and_only_process_0_writes(launched, hosts):
    tmp = launched["tmp"]
    assert hosts == [0, 0], [_log(tmp, "hosts", i)[-3000:] for i in range(2)]
    batch = tmp / "hosts" / "host0" / "batch"
    summary = json.loads((batch / "summary.json").read_text())
    assert summary["devices"] == 2 and summary["runs"] == 2 and summary["env_steps"] == 1500
    assert (batch / run_io.RESUME_FILE).is_file()
    for label in ("seed0", "seed1"):
        assert (batch / label / "checkpoint.msgpack").is_file() and (batch / label / "metrics.csv").is_file()
    # Process 1 ran the same command in its own directory and wrote nothing there.
    assert [p.name for p in (tmp / "hosts" / "host1").iterdir() if p.name != "MUJOCO_LOG.TXT"] == []


@pytest.mark.slow
def test_two_processes_give_the_rows_of_one_process_with_two_devices(launched, hosts, two_devices):
    out, _, _ = two_devices
    batch = launched["tmp"] / "hosts" / "host0" / "batch"
    assert hosts == [0, 0]
    config = json.loads((batch / "config.json").read_text())
    assert config["out"] == "batch" and {**config, "out": None} == out["config"]  # the batch of SCRIPT
    # Each device runs the same per-device program (a block of 1 run) in both layouts: the rows agree
    # exactly, floats included (measured; unlike the unsharded program, see the top of this file).
    for label, script_rows in zip(("seed0", "seed1"), out["rows"][0]):
        rows = run_io.read_metrics_csv(batch / label / "metrics.csv")
        assert _without_timings(rows) == _without_timings(script_rows)
        assert [r["env_steps"] for r in rows] == [600, 1000, 1500]


@pytest.mark.slow  # needs the launched two-process batch: `pytest -m slow`
def test_a_refusal_by_process_0_stops_every_process_alike(launched):
    tmp = launched["tmp"]
    assert launched["codes"]["refused"] == [2, 2], [_log(tmp, "refused", i)[-3000:] for i in range(2)]
    lead, other = _log(tmp, "refused", 0), _log(tmp, "refused", 1)
    assert "train.py: error: output directory batch already exists" in lead
    assert "train.py: error: output directory batch already exists" in other and "(checked by process 0)" in other
    assert not (tmp / "refused" / "host1" / "batch").exists()
