"""Stochastic Actor-Critic (paper section 5, Algorithm 1), as pure functions.

One distributional critic Q(s,a) = N(mu, sigma^2) trained by Gaussian NLL on a
beta-pessimistic TD target; a tanh-Gaussian policy maximising
mu - beta*sigma + entropy; a learned temperature; a Polyak-averaged target
critic. Monte-Carlo dropout is on in every forward pass of training: TD target
(unless ``target_dropout`` is off), critic update and policy update.

``make_stac(cfg, obs_size, action_size)`` returns an :class:`~stac_brax.agent.Agent`: pure
``init``/``act``/``update``/``critic_value`` closures over the static parts
(network shapes, optimisers). Hyperparameters that a sweep may vary (gamma,
beta, polyak, target entropy) travel as the traced pytree :class:`STACHyperparams`.
"""

from __future__ import annotations

from typing import Optional

import flax.struct
import jax
import jax.numpy as jnp

from stac_brax.agent import UPDATE_METRICS, Agent, TrainState, adam, finish_update, initial_train_fields, optimizer_step
from stac_brax.networks import (
    GaussianCritic,
    TanhGaussianPolicy,
    tanh_gaussian_log_prob_pre_tanh,
    tanh_gaussian_sample,
)
from stac_brax.replay_buffer import Transition


@flax.struct.dataclass
class STACHyperparams:
    """Traced hyperparameters of the update (scalars, or arrays when vmapped)."""

    gamma: jax.Array
    beta: jax.Array
    polyak: jax.Array
    target_entropy: jax.Array
    critic_lr: jax.Array
    actor_lr: jax.Array
    alpha_lr: jax.Array
    # None: no dropout (no mask drawn); an array: the traced rate, so that one nonzero
    # rate for another reuses the compiled program.
    dropout: Optional[jax.Array] = None




# -- the paper's equations, unit-tested on their own ---------------------------

def gaussian_nll(mu: jax.Array, sigma: jax.Array, target: jax.Array) -> jax.Array:
    """Eq. 17: mean over the batch of -log N(target | mu, sigma^2)."""
    return jnp.mean(0.5 * jnp.log(2.0 * jnp.pi) + jnp.log(sigma) + 0.5 * jnp.square((target - mu) / sigma))


def pessimistic_td_target(reward, terminated, next_mu, next_sigma, next_log_prob, gamma, beta, alpha):
    """Eq. 15: r + gamma (1 - terminated) (mu' - beta sigma' - alpha log pi(a'|s')).

    Only true termination zeroes the bootstrap; a time-limit truncation is
    stored with terminated = 0 and bootstraps like any other step.
    All array arguments are (batch,).
    """
    soft_next_value = next_mu - beta * next_sigma - alpha * next_log_prob
    return reward + gamma * (1.0 - terminated) * soft_next_value


def policy_objective(log_prob, mu, sigma, beta, alpha):
    """Eq. 18 as a loss to minimise: mean of alpha log pi(a|s) - (mu - beta sigma)."""
    return jnp.mean(alpha * log_prob - (mu - beta * sigma))


# -- Algorithm 1 -----------------------------------------------------------------

def make_stac(cfg, obs_size: int, action_size: int) -> Agent:
    """Builds STAC for a resolved :class:`stac_brax.config.Config`."""
    hidden = tuple(cfg.hidden)
    policy = TanhGaussianPolicy(action_size=action_size, widths=hidden, dropout_rate=cfg.dropout)
    critic = GaussianCritic(widths=hidden, dropout_rate=cfg.dropout)
    actor_opt = critic_opt = alpha_opt = adam()
    target_deterministic = not cfg.target_dropout

    def init(key) -> TrainState:
        return TrainState(**initial_train_fields(key, policy, critic, actor_opt, critic_opt, alpha_opt,
                                                 cfg.init_alpha, obs_size, action_size))

    def networks(hp):
        """Policy and critic with the run's dropout rate: traced, or none at all."""
        if hp is None or hp.dropout is None:
            return policy, critic
        return policy.clone(dropout_rate=hp.dropout), critic.clone(dropout_rate=hp.dropout)

    def sample_action(actor_params, obs, key, hp):
        k_drop, k_noise = jax.random.split(key)
        mean, log_std = networks(hp)[0].apply(actor_params, obs, deterministic=False, rngs={"dropout": k_drop})
        return tanh_gaussian_sample(mean, log_std, k_noise)

    def act(state: TrainState, obs, key, deterministic: bool = False, hparams=None):
        if deterministic:
            mean, _ = policy.apply(state.actor_params, obs, deterministic=True)
            return jnp.tanh(mean)
        return sample_action(state.actor_params, obs, key, hparams)[0]

    def critic_value(state: TrainState, obs, action):
        return critic.apply(state.critic_params, obs, action, deterministic=True)

    def log_prob(state: TrainState, obs, action):
        mean, log_std = policy.apply(state.actor_params, obs, deterministic=True)
        # Clip so that a deterministic tanh(mean) that rounded to +-1 stays finite.
        u = jnp.arctanh(jnp.clip(action, -1.0 + 1e-6, 1.0 - 1e-6))
        return tanh_gaussian_log_prob_pre_tanh(u, mean, log_std)

    def td_target(state: TrainState, batch: Transition, next_action_key, target_dropout_key, hp):
        """Eq. 15 for a batch (b,): the lagged critic at a' ~ pi(.|s'), gradient stopped."""
        next_action, next_log_prob = sample_action(state.actor_params, batch.next_obs, next_action_key, hp)
        next_mu, next_sigma = networks(hp)[1].apply(
            state.target_critic_params, batch.next_obs, next_action,
            deterministic=target_deterministic, rngs={"dropout": target_dropout_key},
        )
        target = pessimistic_td_target(batch.reward, batch.terminated, next_mu, next_sigma, next_log_prob,
                                       hp.gamma, hp.beta, jnp.exp(state.log_alpha))
        return jax.lax.stop_gradient(target)

    def update(state: TrainState, batch: Transition, key, hp: STACHyperparams):
        k_next, k_target, k_critic, k_actor, k_actor_critic = jax.random.split(key, 5)
        alpha = jnp.exp(state.log_alpha)
        target = td_target(state, batch, k_next, k_target, hp)
        critic_ = networks(hp)[1]

        def critic_loss_fn(params):
            mu, sigma = critic_.apply(params, batch.obs, batch.action, deterministic=False,
                                     rngs={"dropout": k_critic})
            return gaussian_nll(mu, sigma, target), (mu, sigma)

        (critic_loss, (mu, sigma)), critic_grads = jax.value_and_grad(critic_loss_fn, has_aux=True)(
            state.critic_params
        )
        critic_params, critic_opt_state = optimizer_step(critic_opt, critic_grads, state.critic_opt_state,
                                                         state.critic_params, hp.critic_lr)

        # Policy improvement against the freshly updated critic (Algorithm 1 order).
        def actor_loss_fn(params):
            action, log_prob_ = sample_action(params, batch.obs, k_actor, hp)
            q_mu, q_sigma = critic_.apply(critic_params, batch.obs, action, deterministic=False,
                                         rngs={"dropout": k_actor_critic})
            return policy_objective(log_prob_, q_mu, q_sigma, hp.beta, alpha), log_prob_

        (actor_loss, log_prob_), actor_grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(
            state.actor_params
        )
        actor_params, actor_opt_state = optimizer_step(actor_opt, actor_grads, state.actor_opt_state,
                                                       state.actor_params, hp.actor_lr)
        new_state, alpha_loss = finish_update(state, alpha_opt, hp, critic_params=critic_params,
                                              critic_opt_state=critic_opt_state, actor_params=actor_params,
                                              actor_opt_state=actor_opt_state, log_prob=log_prob_)
        metrics = {
            "critic_loss": critic_loss,
            "actor_loss": actor_loss,
            "alpha_loss": alpha_loss,
            "mu": jnp.mean(mu),
            "sigma": jnp.mean(sigma),
            "td_target": jnp.mean(target),
            "entropy": -jnp.mean(log_prob_),
            "alpha": alpha,
        }
        return new_state, metrics

    hparams = STACHyperparams(
        gamma=jnp.asarray(cfg.gamma, jnp.float32),
        # --beta auto or bandit: where its rule starts; the loop then moves it (stac_brax.loop).
        beta=jnp.asarray(cfg.initial_beta, jnp.float32),
        polyak=jnp.asarray(cfg.polyak, jnp.float32),
        target_entropy=jnp.asarray(cfg.target_entropy, jnp.float32),
        critic_lr=jnp.asarray(cfg.critic_lr, jnp.float32),
        actor_lr=jnp.asarray(cfg.actor_lr, jnp.float32),
        alpha_lr=jnp.asarray(cfg.alpha_lr, jnp.float32),
        dropout=jnp.asarray(cfg.dropout, jnp.float32) if cfg.dropout > 0 else None,
    )
    def sample(state: TrainState, obs, key, hparams):
        return sample_action(state.actor_params, obs, key, hparams)

    return Agent(init=init, act=act, update=update, critic_value=critic_value, log_prob=log_prob,
                 td_target=td_target, hparams=hparams, metric_names=UPDATE_METRICS, on_episodes=None,
                 sample=sample)
