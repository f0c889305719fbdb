"""What every algorithm shares: the Agent interface, the train state and the update's tail.

STAC (:mod:`stac_brax.algos.stac`) and the baselines (:mod:`stac_brax.algos`) are
each an :class:`Agent` of pure functions. They share the train state's layout
(actor, critic and target critic parameters, three Adam states, log alpha, the
update count) and the end of every update: one temperature step (the paper's
eq. 19), Polyak averaging of the target critic and the step count.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import flax.struct
import jax
import jax.numpy as jnp
import optax


@flax.struct.dataclass
class TrainState:
    """Everything the update changes: parameters, optimiser states, temperature."""

    actor_params: dict
    critic_params: dict
    target_critic_params: dict
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    alpha_opt_state: optax.OptState
    log_alpha: jax.Array  # ()
    num_updates: jax.Array  # int32 ()


# The update metrics of every algorithm, in logging order (the loop averages them over a chunk).
UPDATE_METRICS = ("critic_loss", "actor_loss", "alpha_loss", "mu", "sigma", "td_target", "entropy", "alpha")


class RuleStep(NamedTuple):
    """What the loop hands a :class:`HparamRule` after each vector step."""

    agent: "Agent"  # the agent whose hyperparameter the rule moves (its critic_value, sample, ...)
    train: object  # the train state after this step's updates
    buffer: object  # the replay buffer, this step's rows included
    env_state: object  # the envs after this step: info["last_return"] and done of the episodes that ended
    env_steps: jax.Array  # int32 (), transitions collected so far, this step's included
    key: Optional[jax.Array]  # the step's own draw where the rule asks for one (draws_key), else None


class HparamRule(NamedTuple):
    """A rule that moves one of the agent's traced hyperparameters as training goes
    (STAC's ``--beta auto`` and ``--beta bandit``: :mod:`stac_brax.algos.beta_auto`,
    :mod:`stac_brax.algos.beta_bandit`).

    The agent that uses one declares it (``Agent.rule``); the loop carries its state in
    ``LoopState.rule_state``, calls ``step`` after every vector step and logs ``metrics``
    once per chunk. The state is a pytree of arrays (vmapped over runs, saved in the resume
    state).
    """

    init: Callable  # (run key, hparams) -> (rule state, hparams the first step uses)
    step: Callable  # (rule state, hparams, RuleStep) -> (rule state, hparams of the next step)
    metrics: Callable  # (rule state, hparams) -> {name: float32 ()}, logged once per chunk
    # The replay buffer also keeps, per row, the acting sample's log pi(a|s) (the warm-up's
    # uniform density) and the time-limit flag; acting goes through Agent.sample.
    stores_episodes: bool = False
    draws_key: bool = False  # step needs a key of its own each vector step
    summary_metrics: tuple = ()  # metrics whose last value the run's summary keeps as final_<name>


class Agent(NamedTuple):
    """Pure functions of one algorithm; ``hparams`` is their default hyperparameters.

    Shared by STAC and the baselines in :mod:`stac_brax.algos`. Every agent's
    train state has ``log_alpha`` and ``num_updates`` and its hparams a
    ``gamma`` (evaluation and the runner read them); ``update`` returns exactly
    the scalar metrics named in ``metric_names``.
    """

    init: Callable  # key -> TrainState
    act: Callable  # (TrainState, obs (n, obs_dim), key, deterministic, hparams) -> action (n, act_dim)
    update: Callable  # (TrainState, Transition (b, ...), key, hparams) -> (TrainState, metrics)
    critic_value: Callable  # (TrainState, obs, action) -> (mu, sigma) (baselines: mean, spread), dropout off
    log_prob: Callable  # (TrainState, obs, action) -> log pi(action|obs), dropout off
    td_target: Callable  # (TrainState, Transition, next_action_key, dropout_key, hparams) -> (b,) or (b, atoms)
    hparams: object  # a traced pytree of scalars (STACHyperparams for STAC)
    metric_names: tuple = UPDATE_METRICS  # the keys of update's metrics, in logging order
    # (TrainState, episode_returns (n,), done (n,)) -> TrainState, called by the loop after
    # every vector step with the returns of the envs whose episode just ended; None: no hook.
    on_episodes: Optional[Callable] = None
    # (TrainState, obs (n, obs_dim), key, hparams) -> (action, log pi(action|obs)): the acting
    # policy's sample with its own log-prob (dropout as in acting); None where not provided.
    sample: Optional[Callable] = None
    # A rule that moves a hyperparameter during training (HparamRule), or None.
    rule: Optional[HparamRule] = None
    # Metrics whose last value the run's summary keeps as final_<name> (a learned hyperparameter).
    summary_metrics: tuple = ()


def temperature_loss(log_alpha, log_prob, target_entropy):
    """Eq. 19: alpha * (entropy estimate - target entropy), gradient to log alpha only."""
    return jnp.exp(log_alpha) * jnp.mean(-jax.lax.stop_gradient(log_prob) - target_entropy)


def polyak_update(target_params, params, polyak):
    """theta_bar <- rho theta_bar + (1 - rho) theta, leaf by leaf."""
    return jax.tree_util.tree_map(lambda t, p: polyak * t + (1.0 - polyak) * p, target_params, params)


def adam() -> optax.GradientTransformation:
    """Adam with a unit step: :func:`optimizer_step` multiplies in the traced learning rate.

    ``lr * (-1 * direction)`` equals ``optax.adam(lr)``'s ``-lr * direction`` bit for
    bit, and a learning rate that is a traced hyperparameter changes no compiled program.
    """
    return optax.adam(1.0)


def optimizer_step(opt: optax.GradientTransformation, grads, opt_state, params, lr):
    """One step of ``opt`` (from :func:`adam`) scaled by ``lr``: ``(new params, new optimiser state)``."""
    updates, opt_state = opt.update(grads, opt_state)
    updates = jax.tree_util.tree_map(lambda u: lr * u, updates)
    return optax.apply_updates(params, updates), opt_state


def finish_update(state, alpha_opt, hp, *, critic_params, critic_opt_state, actor_params, actor_opt_state,
                  log_prob):
    """The tail of every update (STAC's and the baselines'): one temperature step
    on the policy step's ``log_prob`` (b,), Polyak averaging of the target
    critic toward the updated ``critic_params``, and the step count.

    Returns ``(new state, alpha_loss)``; ``state`` may be any TrainState-like
    dataclass (extra fields, e.g. TOP's bandit, are kept).
    """
    alpha_loss, alpha_grad = jax.value_and_grad(temperature_loss)(state.log_alpha, log_prob, hp.target_entropy)
    log_alpha, alpha_opt_state = optimizer_step(alpha_opt, alpha_grad, state.alpha_opt_state, state.log_alpha,
                                               hp.alpha_lr)
    new_state = state.replace(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=polyak_update(state.target_critic_params, critic_params, hp.polyak),
        actor_opt_state=actor_opt_state,
        critic_opt_state=critic_opt_state,
        alpha_opt_state=alpha_opt_state,
        log_alpha=log_alpha,
        num_updates=state.num_updates + 1,
    )
    return new_state, alpha_loss


def initial_train_fields(key, policy, critic, actor_opt, critic_opt, alpha_opt, init_alpha: float,
                         obs_size: int, action_size: int) -> dict:
    """The fields of a fresh :class:`TrainState` (shared by STAC and the baselines).

    The target critic starts as a copy of the critic; alpha starts at ``init_alpha``.
    """
    k_actor, k_critic = jax.random.split(key)
    obs = jnp.zeros((1, obs_size), jnp.float32)
    action = jnp.zeros((1, action_size), jnp.float32)
    actor_params = policy.init(k_actor, obs, deterministic=True)
    critic_params = critic.init(k_critic, obs, action, deterministic=True)
    log_alpha = jnp.log(jnp.asarray(init_alpha, jnp.float32))
    return dict(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=critic_params,
        actor_opt_state=actor_opt.init(actor_params),
        critic_opt_state=critic_opt.init(critic_params),
        alpha_opt_state=alpha_opt.init(log_alpha),
        log_alpha=log_alpha,
        num_updates=jnp.zeros((), jnp.int32),
    )
