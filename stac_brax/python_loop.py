"""A per-step Python-loop reference trainer, for wall-clock comparison with the fused loop.

The same algorithm, networks, envs, replay buffer and evaluation as
:mod:`stac_brax.loop`, driven the way SB3/CleanRL-style trainers drive it: a
Python ``for`` loop over vector steps that dispatches one jitted call each for

1. acting (uniform random actions during warm-up, else the policy with dropout),
2. the batched env step,
3. the replay-buffer insert (plus the episode counters the loop logs),
4. every gradient update (a minibatch sample and one update), ``num_envs * utd``
   calls per vector step once ``start_steps`` transitions are stored,
5. the agent's ``on_episodes`` hook, where it has one (TOP-SAC).

Random keys are split in exactly the order of ``loop.make_chunk``, and
:func:`run_chunk` is a drop-in for its ``chunk(loop_state) -> (loop_state,
metrics)``: from the same LoopState both give the same state and metrics up to
float rounding (XLA fuses the MJX step differently inside a scan, ~1e-7 per
step; tested). Over a whole run that rounding grows like any perturbation of
RL training (an unstable env, Adam's sign-like first steps), so two whole runs
of the same seed agree in every count (transitions, updates, rows, columns),
not digit for digit. Metrics rows are logged per
``cfg.steps_per_chunk`` vector steps, as in the fused loop.

Each part (act, env step, insert, the vector step's updates, evaluation) is
followed by ``block_until_ready`` on one small output, so its time is
measured; the rest of the training wall-clock is the Python loop's own
overhead. The summary holds the split (``act_seconds``, ``env_seconds``,
``insert_seconds``, ``update_seconds``, ``overhead_seconds``,
``eval_seconds``). The waits keep Python from dispatching the next call while
one runs; ``timed=False`` drops them (and the split) to measure that overlap.

The runner drives it like the fused loop (``runner.train`` with ``cfg.loop ==
"python"``): one schedule of chunks, evaluations, rows, checkpoints and outputs.
:func:`compile_programs` compiles the calls; :func:`for_run` wraps them with a
fresh time split as the runner's ``init`` / ``chunk`` / ``evaluate``. Resume works
as for the fused loop; ``--seeds`` and ``--sweep`` need the fused loop (ConfigError).
"""

from __future__ import annotations

import time
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from stac_brax import envs
from stac_brax import loop
from stac_brax.config import Config, ConfigError
from stac_brax.eval_rollouts import make_evaluate
from stac_brax.loop import EPISODE_TOTALS, LoopState, chunk_averages, init_loop_state
# The split of the training wall-clock recorded in the summary (seconds); overhead is the rest.
TIMED_PARTS = ("act", "env", "insert", "update", "on_episodes")


class Programs(NamedTuple):
    """The Python loop's compiled calls (each compiled once, ahead of time)."""

    init: object  # (key, hparams) -> LoopState
    act_random: object  # key -> (action, next loop key, update keys)
    act_policy: object  # (TrainState, obs, key, hparams) -> (action, next loop key, update keys)
    env_step: object  # (env State, action) -> env State
    insert: object  # (buffer, totals, obs, action, env State) -> (buffer, totals); donates buffer, totals
    update: object  # (TrainState, sums, buffer, key, hparams) -> (TrainState, sums); donates TrainState, sums
    on_episodes: Optional[object]  # (TrainState, env State) -> TrainState, or None
    finish_chunk: object  # (sums, totals, TrainState) -> the fused chunk's metrics dict
    evaluate: object  # (TrainState, key, hparams) -> eval metrics
    update_metrics: tuple  # the agent's metric_names
    seconds: float  # compile time of all of them
    timed: bool = True  # each part waits for its result, so that the time split is measured


def _zeros(names) -> dict:
    return {name: jnp.zeros((), jnp.float32) for name in names}


def make_programs(cfg, env, agent) -> dict:
    """The un-jitted calls of one vector step, composed from ``loop``'s vector-step pieces."""
    if agent.rule is not None:  # config.validate says so first, naming the flag
        raise ValueError("the python loop runs no hyperparameter rule (Agent.rule); use the fused loop")
    num_envs, action_size = cfg.num_envs, env.action_size
    updates_per_step = cfg.updates_per_vector_step
    update_metrics = tuple(agent.metric_names)

    def split_step_key(key):
        # The fused step's keys; the update keys come back as separate outputs, so that the
        # Python loop passes them on without an indexing op per update.
        key, k_act, k_random, k_update = loop.step_keys(key)
        return key, k_act, k_random, tuple(loop.update_keys(k_update, updates_per_step))

    def act_random(key):
        key, _, k_random, keys = split_step_key(key)
        return loop.random_actions(k_random, num_envs, action_size), key, keys

    def act_policy(train, obs, key, hparams):
        key, k_act, _, keys = split_step_key(key)
        return agent.act(train, obs, k_act, hparams=hparams), key, keys

    def insert(buffer, totals, obs, action, env_state):
        sums = loop.episode_sums(env_state)
        return loop.store_step(buffer, obs, action, env_state), {k: totals[k] + sums[k] for k in EPISODE_TOTALS}

    def update(train, sums, buffer, key, hparams):
        train, metrics = loop.sampled_update(cfg, agent, train, buffer, key, hparams)
        new_sums = {name: sums[name] + metrics[name] for name in update_metrics}
        new_sums["updates"] = sums["updates"] + 1.0
        return train, new_sums

    def on_episodes(train, env_state):
        return agent.on_episodes(train, env_state.info["last_return"], env_state.done)

    def finish_chunk(sums, totals, train):
        return chunk_averages({**sums, **totals}, update_metrics, train)

    return dict(act_random=act_random, act_policy=act_policy, env_step=envs.batch_step(env), insert=insert,
                update=update, on_episodes=on_episodes if agent.on_episodes is not None else None,
                finish_chunk=finish_chunk)


def compile_programs(setup, evaluate=None) -> Programs:
    """Compiles every call of the Python loop for ``setup`` (a runner.Setup; shapes are static).

    ``evaluate``: an already compiled evaluation (e.g. ``runner.compile_run(setup).evaluate``),
    to share it with a fused run of the same setup.
    """
    cfg, env, agent, eval_env = setup
    fns = make_programs(cfg, env, agent)
    t0 = time.perf_counter()
    key = jax.random.key(0)
    init_fn = jax.jit(lambda k, hparams: init_loop_state(cfg, env, agent, k, hparams))
    init = init_fn.lower(key, agent.hparams).compile()
    ls = jax.eval_shape(init_fn, key, agent.hparams)
    sums = jax.eval_shape(lambda: _zeros(tuple(agent.metric_names) + ("updates",)))
    totals = jax.eval_shape(lambda: _zeros(EPISODE_TOTALS))
    action = jax.ShapeDtypeStruct((cfg.num_envs, env.action_size), jnp.float32)
    obs = ls.env_state.obs
    programs = dict(
        init=init,
        act_random=jax.jit(fns["act_random"]).lower(key).compile(),
        act_policy=jax.jit(fns["act_policy"]).lower(ls.train, obs, key, ls.hparams).compile(),
        env_step=jax.jit(fns["env_step"]).lower(ls.env_state, action).compile(),
        insert=jax.jit(fns["insert"], donate_argnums=(0, 1)).lower(ls.buffer, totals, obs, action,
                                                                   ls.env_state).compile(),
        update=jax.jit(fns["update"], donate_argnums=(0, 1)).lower(ls.train, sums, ls.buffer, key,
                                                                   ls.hparams).compile(),
        on_episodes=(jax.jit(fns["on_episodes"], donate_argnums=0).lower(ls.train, ls.env_state).compile()
                     if fns["on_episodes"] is not None else None),
        finish_chunk=jax.jit(fns["finish_chunk"]).lower(sums, totals, ls.train).compile(),
        evaluate=evaluate or jax.jit(make_evaluate(cfg, eval_env, agent)).lower(ls.train, key, ls.hparams).compile(),
    )
    return Programs(**programs, update_metrics=tuple(agent.metric_names), seconds=time.perf_counter() - t0)


def check_supported(cfg: Config) -> None:
    """ConfigError for what only the fused loop does: several seeds, sweeps."""
    if cfg.seeds != 1 or cfg.sweep:
        raise ConfigError("--seeds and --sweep need --loop fused; the python loop trains one run")


def new_timings() -> dict:
    """Seconds per timed part of :func:`run_chunk`, accumulated across chunks."""
    return {part: 0.0 for part in TIMED_PARTS}


def run_chunk(programs: Programs, cfg, ls: LoopState, timings: Optional[dict] = None):
    """``loop.make_chunk``'s ``chunk(ls) -> (ls, metrics)``, one jitted call at a time.

    Runs up to ``cfg.steps_per_chunk`` vector steps (none past ``total_steps``),
    adding each part's seconds to ``timings`` (only if ``programs.timed``: each
    part then waits for its result). ``ls``'s buffer and train state are donated
    to the compiled calls.
    """
    timings = new_timings() if timings is None else timings
    timed = programs.timed
    clock = time.perf_counter

    def lap(part: str, since: float, result) -> float:
        if not timed:
            return since
        result.block_until_ready()
        now = clock()
        timings[part] += now - since
        return now

    env_state, buffer, train_state, hparams, key = ls.env_state, ls.buffer, ls.train, ls.hparams, ls.key
    env_steps = int(ls.env_steps)
    sums = _zeros(tuple(programs.update_metrics) + ("updates",))
    totals = _zeros(EPISODE_TOTALS)
    for _ in range(cfg.steps_per_chunk):
        if env_steps >= cfg.total_steps:
            break
        t = clock()
        if env_steps < cfg.start_steps:
            action, key, update_keys = programs.act_random(key)
        else:
            action, key, update_keys = programs.act_policy(train_state, env_state.obs, key, hparams)
        t = lap("act", t, action)

        obs = env_state.obs
        env_state = programs.env_step(env_state, action)
        t = lap("env", t, env_state.reward)

        buffer, totals = programs.insert(buffer, totals, obs, action, env_state)
        t = lap("insert", t, buffer.ptr)

        env_steps += cfg.num_envs
        if env_steps >= cfg.start_steps:
            for update_key in update_keys:
                train_state, sums = programs.update(train_state, sums, buffer, update_key, hparams)
            t = lap("update", t, sums["updates"])
        if programs.on_episodes is not None:
            train_state = programs.on_episodes(train_state, env_state)
            lap("on_episodes", t, train_state.num_updates)
    ls = LoopState(env_state=env_state, buffer=buffer, train=train_state, hparams=hparams, key=key,
                   env_steps=jnp.asarray(env_steps, jnp.int32))
    return ls, programs.finish_chunk(sums, totals, train_state)


class RunPrograms:
    """One run's Python-loop programs as the runner drives them: ``init``, ``chunk``,
    ``evaluate``, ``seconds`` and ``devices`` as in ``runner.Compiled``, plus the time
    split of this run's chunks (the summary's ``summary_fields``)."""

    loop = "python"
    devices = 1

    def __init__(self, programs: Programs, cfg: Config):
        self.programs, self.cfg, self.timings = programs, cfg, new_timings()
        self.init, self.evaluate, self.seconds = programs.init, programs.evaluate, programs.seconds

    def chunk(self, ls: LoopState):
        return run_chunk(self.programs, self.cfg, ls, self.timings)

    def summary_fields(self, train_seconds: float) -> dict:
        """The split of ``train_seconds``: each timed part, and the Python loop's own overhead."""
        fields = {"loop": "python", "overhead_seconds": round(train_seconds - sum(self.timings.values()), 3)}
        fields.update({f"{part}_seconds": round(s, 3) for part, s in self.timings.items()})
        return fields

    def describe(self, summary: dict) -> str:
        """The split for the closing line."""
        return ", ".join(f"{part} {summary[f'{part}_seconds']:.1f}s" for part in TIMED_PARTS + ("overhead",))


def for_run(programs: Programs, cfg: Config) -> RunPrograms:
    """``programs`` for one run of ``cfg`` (a fresh time split; refuses batches of runs)."""
    check_supported(cfg)
    return RunPrograms(programs, cfg)
