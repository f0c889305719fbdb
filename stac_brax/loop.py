"""The fused training loop: act, env step, buffer insert and updates in one scan.

``make_chunk(cfg, env, agent)`` returns ``chunk(loop_state) -> (loop_state,
metrics)``, a pure function that runs ``cfg.steps_per_chunk`` vector steps with
``jax.lax.scan``. One vector step:

1. acts in all ``num_envs`` envs (uniform random actions while fewer than
   ``start_steps`` transitions have been collected, else the policy with dropout),
2. steps them, storing (s, a, r, true s', terminated) in the replay buffer,
3. runs ``num_envs * utd`` gradient updates, once ``start_steps`` transitions
   are in the buffer, so updates per transition equal ``utd`` whatever num_envs,
4. hands the returns of the episodes that just ended to the agent's
   ``on_episodes`` hook, if it has one (TOP-SAC's optimism bandit),
5. runs the agent's hyperparameter rule, if it has one (``Agent.rule``, an
   :class:`~stac_brax.agent.HparamRule`: STAC's ``--beta auto`` and ``--beta bandit``),
   which may move the traced hyperparameters the next step uses.

The loop is generic over the :class:`~stac_brax.agent.Agent` (STAC or a
baseline of :mod:`stac_brax.algos`): it logs the agent's own ``metric_names``
and its rule's metrics.

Vector steps past ``total_steps`` are skipped, so the last chunk stops on time
with the same compiled program. Jit ``chunk`` once and call it chunk after chunk.
"""

from __future__ import annotations

import math
from typing import Optional

import flax.struct
import jax
import jax.numpy as jnp

from stac_brax import envs
from stac_brax import replay_buffer
from stac_brax.replay_buffer import ReplayBuffer, Transition
from stac_brax.agent import Agent, RuleStep


@flax.struct.dataclass
class LoopState:
    """The whole state of a training run, a pytree (vmappable over seeds)."""

    env_state: object  # batched env State, leading axis num_envs
    buffer: ReplayBuffer
    train: object  # the agent's train state (agent.TrainState, or an extension of it)
    hparams: object  # the agent's traced hyperparameters (algos.stac.STACHyperparams for STAC)
    key: jax.Array
    env_steps: jax.Array  # int32 (), transitions collected so far
    # The state of the agent's hyperparameter rule (Agent.rule); None (no leaves) without one.
    rule_state: Optional[object] = None


def stores_episodes(agent: Agent) -> bool:
    """Whether the agent's rule reads episodes back from the buffer (replay_buffer's episode fields)."""
    return agent.rule is not None and agent.rule.stores_episodes


def init_loop_state(cfg, env, agent: Agent, key, hparams=None) -> LoopState:
    """Fresh envs, empty buffer of ``cfg.buffer_capacity`` rows, fresh networks; ``hparams``
    (default: the agent's) as the agent's rule, if any, starts them."""
    k_env, k_agent, k_loop = jax.random.split(key, 3)
    env_state = envs.batch_reset(env)(jax.random.split(k_env, cfg.num_envs))
    buffer = replay_buffer.init(cfg.buffer_capacity, env.observation_size, env.action_size,
                                episode_fields=stores_episodes(agent))
    hparams, rule_state = agent.hparams if hparams is None else hparams, None
    if agent.rule is not None:
        rule_state, hparams = agent.rule.init(key, hparams)
    return LoopState(
        env_state=env_state,
        buffer=buffer,
        train=agent.init(k_agent),
        hparams=hparams,
        key=k_loop,
        env_steps=jnp.zeros((), jnp.int32),
        rule_state=rule_state,
    )


LOOP_METRICS = ("updates", "episodes", "train_return", "train_length")
EPISODE_TOTALS = ("episodes", "train_return", "train_length")


def chunk_metric_names(agent: Agent) -> tuple:
    """The metrics of one chunk: the agent's update metrics, then the loop's own."""
    return tuple(agent.metric_names) + LOOP_METRICS


# -- the pieces of one vector step: the fused scan and the per-step python loop
# (stac_brax.python_loop) are both built from these, so they cannot drift apart.

def step_keys(key, for_rule: bool = False):
    """One vector step's draws: ``(next loop key, k_act, k_random, k_update)``, and with
    ``for_rule`` a fifth key for the agent's rule (``HparamRule.draws_key``)."""
    return tuple(jax.random.split(key, 5 if for_rule else 4))


def random_actions(key, num_envs: int, action_size: int):
    """Warm-up actions, uniform in [-1, 1]: (num_envs, action_size)."""
    return jax.random.uniform(key, (num_envs, action_size), minval=-1.0, maxval=1.0)


def random_action_log_prob(action_size: int) -> float:
    """log density of a warm-up action, uniform on [-1, 1]^action_size: -action_size log 2."""
    return -action_size * math.log(2.0)


def store_step(buffer: ReplayBuffer, obs, action, env_state, log_prob=None) -> ReplayBuffer:
    """Inserts the vector step's (s, a, r, true s', terminated) rows, one per env, in env order;
    with ``log_prob`` (n,) also log pi(a|s) and the truncation flag (the buffer's episode fields)."""
    info = env_state.info
    extra = {} if log_prob is None else {"log_prob": log_prob, "truncated": info["truncated"]}
    return replay_buffer.insert(buffer, Transition(obs=obs, action=action, reward=env_state.reward,
                                                   next_obs=info["next_obs"], terminated=info["terminated"],
                                                   **extra))


def episode_sums(env_state) -> dict:
    """Episodes that ended this vector step, and the sums of their returns and lengths."""
    done, info = env_state.done, env_state.info
    return {"episodes": jnp.sum(done), "train_return": jnp.sum(done * info["last_return"]),
            "train_length": jnp.sum(done * info["last_length"])}


def update_keys(k_update, updates_per_step: int):
    """One key per gradient update of a vector step: (updates_per_step,)."""
    return jax.random.split(k_update, updates_per_step)


def sampled_update(cfg, agent: Agent, train, buffer: ReplayBuffer, key, hparams):
    """One gradient update on a minibatch of ``cfg.batch_size`` rows drawn with ``key``."""
    k_sample, k_update = jax.random.split(key)
    batch = replay_buffer.sample(buffer, k_sample, cfg.batch_size)
    return agent.update(train, batch, k_update, hparams)


def make_chunk(cfg, env, agent: Agent):
    """Builds ``chunk(loop_state) -> (loop_state, metrics)`` (see module docstring).

    metrics: the update metrics averaged over the chunk's updates, ``updates``
    (number run), ``episodes`` (training episodes finished) and their mean
    ``train_return`` / ``train_length`` (0 where none finished).
    """
    num_envs, action_size = cfg.num_envs, env.action_size
    updates_per_step = cfg.updates_per_vector_step
    step_env = envs.batch_step(env)
    update_metrics = tuple(agent.metric_names)
    rule = agent.rule
    keep_log_prob = stores_episodes(agent)
    stat_names = chunk_metric_names(agent)

    def run_updates(train, buffer: ReplayBuffer, hparams, key):
        one_update = lambda train, key: sampled_update(cfg, agent, train, buffer, key, hparams)
        train, metrics = jax.lax.scan(one_update, train, update_keys(key, updates_per_step))
        return train, jax.tree_util.tree_map(jnp.sum, metrics)

    def skip_updates(train, buffer, hparams, key):
        return train, {name: jnp.zeros((), jnp.float32) for name in update_metrics}

    def vector_step(ls: LoopState):
        key, k_act, k_random, k_update, *k_rule = step_keys(ls.key, for_rule=rule is not None and rule.draws_key)
        obs = ls.env_state.obs
        warming_up = ls.env_steps < cfg.start_steps
        log_prob = None
        if keep_log_prob:  # the buffer also keeps the acting sample's log pi(a|s); the warm-up's uniform density
            policy_action, policy_log_prob = agent.sample(ls.train, obs, k_act, ls.hparams)
            log_prob = jnp.where(warming_up, random_action_log_prob(action_size), policy_log_prob)
        else:
            policy_action = agent.act(ls.train, obs, k_act, hparams=ls.hparams)
        action = jnp.where(warming_up, random_actions(k_random, num_envs, action_size), policy_action)

        env_state = step_env(ls.env_state, action)
        buffer = store_step(ls.buffer, obs, action, env_state, log_prob)
        env_steps = ls.env_steps + num_envs
        do_update = env_steps >= cfg.start_steps
        train, update_sums = jax.lax.cond(
            do_update, run_updates, skip_updates, ls.train, buffer, ls.hparams, k_update
        )
        if agent.on_episodes is not None:
            # E.g. TOP's bandit: learns from the returns of the episodes that just ended.
            train = agent.on_episodes(train, env_state.info["last_return"], env_state.done)
        stats = dict(update_sums)
        stats["updates"] = jnp.where(do_update, updates_per_step, 0).astype(jnp.float32)
        stats.update(episode_sums(env_state))
        new_ls = ls.replace(env_state=env_state, buffer=buffer, train=train, key=key, env_steps=env_steps)
        if rule is not None:  # the next vector step acts and updates with the hyperparameters it sets
            rule_state, hparams = rule.step(ls.rule_state, ls.hparams, RuleStep(
                agent=agent, train=train, buffer=buffer, env_state=env_state, env_steps=env_steps,
                key=k_rule[0] if k_rule else None))
            new_ls = new_ls.replace(rule_state=rule_state, hparams=hparams)
        return new_ls, stats

    def idle_step(ls: LoopState):
        zeros = {name: jnp.zeros((), jnp.float32) for name in stat_names}
        return ls, zeros

    def scan_body(ls: LoopState, _):
        return jax.lax.cond(ls.env_steps < cfg.total_steps, vector_step, idle_step, ls)

    def chunk(ls: LoopState):
        ls, stats = jax.lax.scan(scan_body, ls, None, length=cfg.steps_per_chunk)
        sums = jax.tree_util.tree_map(jnp.sum, stats)
        metrics = chunk_averages(sums, update_metrics, ls.train)
        if rule is not None:
            metrics.update(rule.metrics(ls.rule_state, ls.hparams))
        return ls, metrics

    return chunk


def chunk_averages(sums: dict, update_metrics: tuple, train) -> dict:
    """A chunk's metrics from its sums: update metrics per update, episode stats per
    finished episode, and ``nonfinite_params`` (the divergence guard's view of ``train``)."""
    updates = jnp.maximum(sums["updates"], 1.0)
    episodes = jnp.maximum(sums["episodes"], 1.0)
    metrics = {name: sums[name] / updates for name in update_metrics}
    metrics["updates"] = sums["updates"]
    metrics["episodes"] = sums["episodes"]
    metrics["train_return"] = sums["train_return"] / episodes
    metrics["train_length"] = sums["train_length"] / episodes
    metrics["nonfinite_params"] = sum(
        jnp.sum(~jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(train)
        if jnp.issubdtype(x.dtype, jnp.floating)
    ).astype(jnp.float32)
    return metrics
