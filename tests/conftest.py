"""Shared fixtures. Compiled programs are module- or session-scoped: compiling
is the slow part of every JAX test on a 2-core machine."""

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from unittest import mock

import jax
import pytest

# Reuse XLA executables across test processes and reruns (the subprocess
# smoke test compiles the same programs as the in-process tests).
TEST_CACHE = os.path.join(tempfile.gettempdir(), "stac_brax_test_jax_cache")
jax.config.update("jax_compilation_cache_dir", TEST_CACHE)
# train.py and the subprocesses it starts enable the cache the environment names: the same one.
os.environ["STAC_BRAX_COMPILE_CACHE"] = TEST_CACHE
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

from stac_brax.config import Config  # noqa: E402

# A small task that STAC learns in a few thousand transitions.
TINY = Config(
    env="inverted_pendulum",
    num_envs=4,
    utd=1,
    total_steps=3000,
    start_steps=500,
    buffer_size=10_000,
    batch_size=64,
    eval_every=1000,
    eval_episodes=4,
    hidden=(32, 32),
    dropout=0.01,
    beta=0.5,
    target_entropy=-1.0,
    episode_length=200,
    chunk_steps=200,
)


@pytest.fixture(scope="session")
def tiny_cfg():
    return TINY


@pytest.fixture(scope="session")
def tiny_setup():
    from stac_brax import runner

    return runner.prepare(TINY)


@pytest.fixture(scope="session")
def tiny_compiled(tiny_setup):
    from stac_brax import runner

    return runner.compile_run(tiny_setup)


@pytest.fixture(scope="session")
def tiny_run(tiny_setup, tiny_compiled, tmp_path_factory):
    """One uninterrupted TINY run with its run directory, shared by several test modules."""
    from stac_brax import runner

    out = tmp_path_factory.mktemp("runs") / "tiny"
    return runner.train(TINY, out=str(out), progress=False, setup=tiny_setup, compiled=tiny_compiled)


def compiled_programs(cfg):
    """``(setup, compiled)`` of ``cfg``, for a module fixture that shares them across its tests."""
    from stac_brax import runner

    setup = runner.prepare(cfg)
    return setup, runner.compile_run(setup)


def without_timings(rows):
    """Metrics rows minus the wall-clock columns, which legitimately differ between runs."""
    return [{k: v for k, v in r.items() if not k.endswith("_seconds")} for r in rows]


@contextlib.contextmanager
def snapshot_checkpoint(env_steps: int, snapshot: Path):
    """Inside the block, copies the run directory to ``snapshot`` when its checkpoint at
    ``env_steps`` is written: what a kill just after that checkpoint leaves behind.
    Yields the list of the transition counts at which checkpoints were written."""
    from stac_brax import run_state

    original = run_state.save_run_state
    saves = []

    def save_and_snapshot(path, loop_state, progress, **kwargs):
        original(path, loop_state, progress, **kwargs)
        saves.append(progress["env_steps"])
        if progress["env_steps"] == env_steps:
            shutil.copytree(Path(path).parent, snapshot)

    with mock.patch.object(run_state, "save_run_state", save_and_snapshot):
        yield saves
