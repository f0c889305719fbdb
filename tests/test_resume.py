"""Runs that survive: resume equals an uninterrupted run, kill -9 leaves loadable files,
the divergence guard stops cleanly, bad resume inputs fail in one line."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from stac_brax import provenance, run_io, run_state, runner
from stac_brax.config import ConfigError
from tests.conftest import TINY, snapshot_checkpoint, without_timings
from tests.test_cli import ROOT, run_cli

CHECKPOINT_EVERY = 800  # checkpoints at 800, 1600, 2400, 3000; evals at 1000, 2000, 3000


def tiny_flags(cfg=TINY, **overrides):
    values = {f: getattr(cfg, f) for f in ("env", "num_envs", "total_steps", "start_steps", "buffer_size",
                                          "batch_size", "eval_every", "eval_episodes", "dropout", "beta",
                                          "target_entropy", "episode_length", "chunk_steps")}
    values.update(overrides)
    args = [x for k, v in values.items() for x in (f"--{k}", str(v))]
    return args + ["--hidden", ",".join(map(str, cfg.hidden))]


def test_resume_from_a_mid_run_snapshot_equals_the_uninterrupted_run(tiny_setup, tiny_compiled, tiny_run,
                                                                       tmp_path):
    # Keep the checkpoint written at 1600 transitions: what a kill between the
    # checkpoints at 1600 and 2400 leaves behind.
    snapshot = tmp_path / "interrupted"
    cfg = TINY.__class__(**{**TINY.__dict__, "checkpoint_every": CHECKPOINT_EVERY})
    with snapshot_checkpoint(1600, snapshot) as saves:
        full = runner.train(cfg, out=str(tmp_path / "full"), progress=False, setup=tiny_setup, compiled=tiny_compiled)
    assert saves == [800, 1600, 2400, 3000]
    assert without_timings(full.rows) == without_timings(tiny_run.rows)  # checkpointing changes nothing
    # The kill came after the eval at 2000 was written: a row newer than the checkpoint.
    shutil.copy(tmp_path / "full" / "metrics.csv", snapshot / "metrics.csv")

    resumed = runner.train(cfg, progress=False, setup=tiny_setup, compiled=tiny_compiled, resume=str(snapshot))
    assert without_timings(resumed.rows) == without_timings(tiny_run.rows)
    final = run_io.read_metrics_csv(snapshot / "metrics.csv")
    assert [r["env_steps"] for r in final] == [1000, 2000, 3000]  # no duplicated or missing rows
    # The rows read back and rewritten keep their integer counts as written ("1000", not "1000.0").
    counts = [line.split(",")[0] for line in (snapshot / "metrics.csv").read_text().splitlines()]
    assert counts == ["env_steps", "1000", "2000", "3000"]
    # Provenance: the first process's segment, then the resumed one's, from the checkpoint on.
    segments = provenance.read(snapshot)
    assert [s["first_transition"] for s in segments] == [0, 1600] and segments[1]["last_transition"] == 3000
    assert set(segments[1]["versions"]) == set(provenance.LIBRARIES) and segments[1]["versions"]["jax"]
    for a, b in zip(jax.tree_util.tree_leaves(resumed.loop_state.train),
                    jax.tree_util.tree_leaves(tiny_run.loop_state.train)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_resumed_segment_closes_the_previous_one_where_it_resumes_from(tmp_path):
    """A --workers batch's parent never checkpoints: stopped part way, its segment ends at
    the resume point, which the slowest worker's checkpoint holds; a recorded end is kept."""
    provenance.start_segment(tmp_path, 0)
    provenance.start_segment(tmp_path, 55_440, resumed=True)
    assert [(s["first_transition"], s["last_transition"]) for s in provenance.read(tmp_path)] == [
        (0, 55_440), (55_440, 55_440)]
    provenance.end_segment(tmp_path, 80_000)
    provenance.start_segment(tmp_path, 60_000, resumed=True)
    assert [s["last_transition"] for s in provenance.read(tmp_path)] == [55_440, 80_000, 60_000]


@pytest.mark.slow  # minutes of training on 2 cores: `pytest -m slow`
def test_kill_9_mid_run_leaves_loadable_files_and_resume_completes(tiny_setup, tmp_path):
    cfg = TINY.__class__(**{**TINY.__dict__, "total_steps": 8000, "eval_every": 2000, "checkpoint_every": 1000})
    out = tmp_path / "killed"
    args = [sys.executable, str(ROOT / "train.py"), *tiny_flags(cfg), "--checkpoint_every", "1000",
            "--out", str(out), "--no_progress"]
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1")
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, cwd=ROOT)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if (out / "metrics.csv").exists() and (out / run_io.RESUME_FILE).exists():
            rows = run_io.read_metrics_csv(out / "metrics.csv")
            if rows:
                break
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it could be killed: " + proc.stderr.read().decode()[-500:]
    proc.send_signal(signal.SIGKILL)
    proc.wait()

    # Whatever moment the kill hit, both files parse.
    rows = run_io.read_metrics_csv(out / "metrics.csv")
    assert rows and all(np.isfinite(list(r.values())).all() for r in rows)
    setup = tiny_setup._replace(cfg=cfg)
    template = jax.eval_shape(lambda k: runner.init_loop_state(cfg, setup.env, setup.agent, k), jax.random.key(0))
    template = jax.tree_util.tree_map(lambda x: jax.numpy.zeros(x.shape, x.dtype)
                                      if not jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)
                                      else jax.random.split(jax.random.key(0), x.shape[0]) if x.shape
                                      else jax.random.key(0), template)
    state, progress = run_state.load_run_state(out / run_io.RESUME_FILE, template)
    assert int(state.env_steps) == progress["env_steps"] >= 1000

    result = subprocess.run([sys.executable, str(ROOT / "train.py"), "--resume", str(out), "--no_progress"],
                            capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    final = run_io.read_metrics_csv(out / "metrics.csv")
    assert [r["env_steps"] for r in final] == [2000, 4000, 6000, 8000]


@pytest.mark.slow  # compiles its own programs for a minute on 2 cores: `pytest -m slow`
def test_divergence_stops_with_one_line_and_keeps_last_good_checkpoint(tmp_path):
    # An absurd learning rate blows the critic up at the first updates (after 500 transitions).
    out = tmp_path / "diverged"
    result = run_cli(*tiny_flags(), "--critic_lr", "1e30", "--checkpoint_every", "200", "--out", str(out),
                     "--no_progress")
    assert result.returncode == 3, result.stderr[-2000:]
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "diverged:" in lines[0] and "before 600 transitions" in lines[0], lines
    payload = run_state.read_run_state(out / run_io.RESUME_FILE)
    assert payload["progress"]["env_steps"] == 400
    # The run's record says so: the report leaves it out, a queue does not train it again.
    summary = json.loads((out / "summary.json").read_text())
    assert summary["diverged"] in lines[0] and summary["env_steps"] < 600 and "train_seconds" in summary
    assert all(np.isfinite(np.asarray(x, dtype=np.float64)).all() for x in payload["leaves"]
               if np.asarray(x).dtype.kind == "f")


@pytest.fixture()
def run_copy(tiny_run, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(tiny_run.run_dir, copy)
    return copy


@pytest.mark.parametrize("case, message", [
    ("not_a_run", "not a run directory"),
    ("no_checkpoint", "no checkpoint to resume from"),
    ("truncated", "is corrupt or truncated"),
    ("garbage", "is corrupt or truncated"),
    ("other_env", "the run has env='inverted_pendulum', not 'hopper'"),
    ("other_algo", "the run has algo='stac', not 'sac'"),
])
def test_bad_resume_inputs_fail_in_one_line(case, message, run_copy, tmp_path):
    args = ["--resume", str(run_copy)]
    resume_file = run_copy / run_io.RESUME_FILE
    if case == "not_a_run":
        args = ["--resume", str(tmp_path)]
    elif case == "no_checkpoint":
        resume_file.unlink()
    elif case == "truncated":
        resume_file.write_bytes(resume_file.read_bytes()[: resume_file.stat().st_size // 2])
    elif case == "garbage":
        resume_file.write_bytes(b"\x00not msgpack at all")
    elif case == "other_env":
        args += ["--env", "hopper"]
    elif case == "other_algo":
        args += ["--algo", "sac"]
    result = run_cli(*args, timeout=120)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1 and message in lines[0], result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.slow  # minutes of training on 2 cores: `pytest -m slow`
def test_overwrite_replaces_an_existing_run_directory(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "old.txt").write_text("old")
    result = run_cli(*tiny_flags(), "--out", str(out), "--overwrite", "--no_progress")
    assert result.returncode == 0, result.stderr[-2000:]
    assert not (out / "old.txt").exists() and (out / "metrics.csv").is_file()


def _holder(run_dir, write_pid=True):
    """A process that takes ``run_dir``'s lock (``write_pid=False``: only the file lock, as in the
    moment before its pid is written) and holds it until killed."""
    take = (f"from stac_brax import run_io; run_io.lock({str(run_dir)!r})" if write_pid else
            f"import fcntl, os; fd = os.open({str(run_dir / run_io.LOCK_FILE)!r}, os.O_RDWR | os.O_CREAT); "
            "fcntl.flock(fd, fcntl.LOCK_EX)")
    proc = subprocess.Popen([sys.executable, "-c", f"{take}; print('locked', flush=True); import time; time.sleep(60)"],
                            stdout=subprocess.PIPE, text=True)
    while (line := proc.stdout.readline()) and line.strip() != "locked":  # a takeover's message first
        pass
    assert line.strip() == "locked"
    return proc


def test_a_directory_a_live_process_writes_is_refused_and_a_dead_ones_lock_taken_over(run_copy, capsys):
    """--resume and --overwrite of a run that another live process is writing stop in one line
    naming that process; once it is gone (killed: its lock file stays), its lock is taken over
    with a message."""
    import train

    owner = _holder(run_copy)
    try:
        assert train.main(["--resume", str(run_copy)]) == 2
        err = capsys.readouterr().err.strip()
        assert err == f"train.py: error: --resume {run_copy}: still being written by process {owner.pid}; " \
                      "stop it or wait for it to end"
        assert train.main(tiny_flags() + ["--out", str(run_copy), "--overwrite"]) == 2
        assert f"--overwrite {run_copy}: still being written by process {owner.pid}" in capsys.readouterr().err
    finally:
        owner.kill()
        owner.wait()
    assert (run_copy / run_io.LOCK_FILE).is_file()
    run_io.check_not_locked(run_copy, "--resume")  # its owner is gone: no refusal
    run_io.lock(run_copy)
    assert f"taking over the lock of process {owner.pid}, which is gone" in capsys.readouterr().out
    run_io.unlock(run_copy)
    assert not (run_copy / run_io.LOCK_FILE).exists()


def test_the_lock_names_its_process_and_one_held_before_its_pid_is_written_is_refused(tmp_path):
    """The lock file holds "<pid>@<host>"; a process that has taken the file lock but not yet
    written its pid still keeps everyone else out; so does a live pid alone (a writer of an
    earlier version, which holds no file lock)."""
    import socket

    run_io.lock(tmp_path)
    assert (tmp_path / run_io.LOCK_FILE).read_text() == f"{os.getpid()}@{socket.gethostname()}\n"
    run_io.lock(tmp_path)  # again from the same process: still ours
    run_io.check_not_locked(tmp_path, "--resume")
    run_io.unlock(tmp_path)
    assert not (tmp_path / run_io.LOCK_FILE).exists()
    owner = _holder(tmp_path, write_pid=False)
    try:
        with pytest.raises(ConfigError, match="another process is starting on it"):
            run_io.lock(tmp_path)
        with pytest.raises(ConfigError, match="another process is starting on it"):
            run_io.check_not_locked(tmp_path, "--resume")
    finally:
        owner.kill()
        owner.wait()
    earlier = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / run_io.LOCK_FILE).write_text(f"{earlier.pid}@{socket.gethostname()}\n")
        with pytest.raises(ConfigError, match=f"still being written by process {earlier.pid}"):
            run_io.lock(tmp_path)
    finally:
        earlier.kill()
        earlier.wait()
    run_io.lock(tmp_path)
    run_io.unlock(tmp_path)


def test_of_two_processes_taking_over_a_gone_process_lock_only_one_gets_it(tmp_path, monkeypatch):
    """Another process that takes over a dead owner's lock between our check and our lock keeps
    it, and we refuse; a lock file its owner removes while we wait for it is not taken for ours."""
    import socket

    host = socket.gethostname()
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    path = tmp_path / run_io.LOCK_FILE
    path.write_text(f"{gone.pid}@{host}\n")
    check, started = run_io.check_not_locked, []

    def check_then_lose_the_race(run_dir, flag):
        check(run_dir, flag)  # the owner is gone: passes
        started.append(_holder(tmp_path))  # the other process takes over first

    monkeypatch.setattr(run_io, "check_not_locked", check_then_lose_the_race)
    try:
        with pytest.raises(ConfigError, match="still being written by process") as refused:
            run_io.lock(tmp_path)
        assert f"process {started[0].pid};" in str(refused.value)
        assert path.read_text() == f"{started[0].pid}@{host}\n"
    finally:
        for proc in started:
            proc.kill()
            proc.wait()
    monkeypatch.setattr(run_io, "check_not_locked", check)
    # We open the file, then its owner removes it on ending and a third process locks a new one.
    flock, third = run_io.fcntl.flock, []

    def flock_after_the_file_is_replaced(fd, operation):
        if operation & run_io.fcntl.LOCK_EX and not third:
            path.unlink()
            third.append(_holder(tmp_path))
        return flock(fd, operation)

    monkeypatch.setattr(run_io.fcntl, "flock", flock_after_the_file_is_replaced)
    try:
        with pytest.raises(ConfigError, match="still being written by process") as refused:
            run_io.lock(tmp_path)
        assert f"process {third[0].pid};" in str(refused.value)
    finally:
        for proc in third:
            proc.kill()
            proc.wait()
    monkeypatch.setattr(run_io.fcntl, "flock", flock)
    assert run_io.lock_owner(tmp_path)[0] == third[0].pid  # the third's lock was left as it was
    run_io.lock(tmp_path)
    assert path.read_text() == f"{os.getpid()}@{host}\n"
    run_io.unlock(tmp_path)


def test_resume_state_is_keyed_by_field_names(tmp_path):
    """A state that gained, lost or reshaped a field is refused naming it; old numbered files still load."""
    import flax.serialization
    import flax.struct
    import jax.numpy as jnp

    @flax.struct.dataclass
    class Old:
        params: dict
        key: jax.Array

    @flax.struct.dataclass
    class New:
        params: dict
        key: jax.Array
        beta: jax.Array

    state = Old(params={"w": jnp.arange(6.0).reshape(2, 3)}, key=jax.random.key(3))
    path = tmp_path / run_io.RESUME_FILE
    run_state.save_run_state(path, state, {"env_steps": 40})
    restored, progress = run_state.load_run_state(path, state)
    np.testing.assert_array_equal(restored.params["w"], state.params["w"])
    assert progress == {"env_steps": 40}
    assert (jax.random.key_data(restored.key) == jax.random.key_data(state.key)).all()

    grown = New(params=state.params, key=state.key, beta=jnp.zeros(()))
    with pytest.raises(ConfigError, match=r"this run has field \.beta, which the checkpoint lacks"):
        run_state.load_run_state(path, grown)
    renamed = Old(params={"v": state.params["w"]}, key=state.key)
    with pytest.raises(ConfigError, match=r"this run has field \.params\['v'\], which the checkpoint lacks"):
        run_state.load_run_state(path, renamed)
    reshaped = Old(params={"w": jnp.zeros((3, 2))}, key=state.key)
    with pytest.raises(ConfigError, match=r"field \.params\['w'\] has shape \(2, 3\) there, \(3, 2\) here"):
        run_state.load_run_state(path, reshaped)

    # The numbered layout of earlier versions.
    leaves = jax.tree_util.tree_leaves(jax.tree_util.tree_map(
        lambda x: jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x, state))
    legacy = {"leaves": {str(i): np.asarray(x) for i, x in enumerate(leaves)}, "progress": {"env_steps": 40}}
    path.write_bytes(flax.serialization.msgpack_serialize(legacy))
    restored, _ = run_state.load_run_state(path, state)
    np.testing.assert_array_equal(restored.params["w"], state.params["w"])


def test_an_earlier_versions_msgpack_state_is_resumed_then_replaced_by_the_npz(tmp_path):
    import flax.serialization

    state = {"buffer": np.arange(12.0, dtype=np.float32).reshape(4, 3), "ptr": np.int32(2)}
    names, leaves = run_state._named_leaves(state)
    legacy = tmp_path / "resume.msgpack"  # what batches trained before the npz format hold
    legacy.write_bytes(flax.serialization.msgpack_serialize(
        {"names": names, "leaves": dict(zip(names, leaves)), "progress": {"env_steps": 40, "diverged": {}}}))
    path = tmp_path / run_io.RESUME_FILE
    assert run_state.existing_resume_path(path) == legacy
    (tmp_path / "config.json").write_text("{}")
    run_state.check_resumable(tmp_path, check_lock=False)  # no resume.npz, yet resumable
    restored, progress = run_state.load_run_state(path, state)
    np.testing.assert_array_equal(restored["buffer"], state["buffer"])
    assert progress == {"env_steps": 40, "diverged": {}} and run_state.read_run_state(path)["progress"] == progress

    run_state.save_run_state(path, restored, {"env_steps": 56, "diverged": {"seed1": "nan"}, "seconds": np.float64(1.5)})
    assert not legacy.exists() and run_state.existing_resume_path(path) == path
    with open(path, "rb") as f:
        assert f.read(4) == b"PK\x03\x04"  # a zip of .npy members, which np.load reads too
    assert sorted(np.load(path).files) == ["leaf0", "leaf1", "state.json"]
    assert run_state.read_run_state(path)["progress"] == {"env_steps": 56, "diverged": {"seed1": "nan"}, "seconds": 1.5}
    restored, _ = run_state.load_run_state(path, state)
    np.testing.assert_array_equal(restored["buffer"], state["buffer"])
    assert int(restored["ptr"]) == 2


MEMORY_PROBE = """
import resource, sys
import jax, jax.numpy as jnp
from stac_brax import run_state

def peak_mib():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

state = {"obs": jnp.ones((100_000, 376)), "next_obs": jnp.ones((100_000, 376)), "key": jax.random.key(0)}
state_mib = 2 * 100_000 * 376 * 4 / 2**20
jax.block_until_ready(state)
before = peak_mib()
run_state.save_run_state(sys.argv[1], state, {"env_steps": 1})
saved = peak_mib()
del state
template = {"obs": jnp.zeros((100_000, 376)), "next_obs": jnp.zeros((100_000, 376)), "key": jax.random.key(1)}
restored, _ = run_state.restore_run_state(run_state.read_run_state(sys.argv[1]), template, release_template=True)
jax.block_until_ready(restored)
print(state_mib, saved - before, peak_mib() - before)
"""


def test_saving_and_resuming_a_big_state_hold_one_copy_of_it(tmp_path):
    # A 5-seed humanoid buffer is 4.6 GB: a save or a resume may not hold it twice.
    out = subprocess.run([sys.executable, "-c", MEMORY_PROBE, str(tmp_path / run_io.RESUME_FILE)],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    state_mib, save_extra, resume_extra = map(float, out.stdout.split())
    # The state is two leaves of 143 MiB. Resuming (as the runner does, into a template
    # it releases) holds at most the template's other leaf, one leaf read from the file
    # and its device copy: 1.5 states, 0.5 above the state saved.
    assert save_extra < 0.25 * state_mib, (state_mib, save_extra)
    assert resume_extra < 0.7 * state_mib, (state_mib, resume_extra)


def test_a_directory_removed_and_made_again_is_locked_again(tmp_path):
    """A process that locked a run directory, removed it and made it again (as --overwrite does)
    takes a new lock, so that other processes are still refused."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    run_io.lock(run_dir)
    shutil.rmtree(run_dir)
    run_dir.mkdir()
    run_io.lock(run_dir)
    assert run_io.lock_owner(run_dir)[0] == os.getpid()
    probe = subprocess.run([sys.executable, "-c", f"from stac_brax import run_io; run_io.lock({str(run_dir)!r})"],
                           capture_output=True, text=True)
    assert probe.returncode != 0 and f"still being written by process {os.getpid()}" in probe.stderr
    run_io.unlock(run_dir)
    assert not (run_dir / run_io.LOCK_FILE).exists()
