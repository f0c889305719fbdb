"""Stochastic Actor-Critic (paper section 5, Algorithm 1), as pure functions.

One distributional critic Q(s,a) = N(mu, sigma^2) trained by Gaussian NLL on a
beta-pessimistic TD target; a tanh-Gaussian policy maximising
mu - beta*sigma + entropy; a learned temperature; a Polyak-averaged target
critic. Monte-Carlo dropout is on in every forward pass of training: TD target
(unless ``target_dropout`` is off), critic update and policy update.

``make_stac(cfg, obs_size, action_size)`` returns an :class:`~stac_brax.agent.Agent`
built on the update skeleton every algorithm shares (:func:`stac_brax.algos.common.build_agent`):
STAC gives it its critic, TD target (eq. 15), critic loss (eq. 17) and policy value
(eq. 18), with the policy's dropout on. Hyperparameters that a sweep may vary (gamma,
beta, polyak, target entropy, learning rates, the dropout rate) travel as the traced
pytree :class:`STACHyperparams`. ``--beta auto`` and ``--beta bandit`` add a rule that
moves beta during training (:data:`BETA_RULES`; the agent's ``rule``, run by the loop).
"""

from __future__ import annotations

from typing import Optional

import flax.struct
import jax
import jax.numpy as jnp

from stac_brax.agent import Agent, TrainState
from stac_brax.algos.beta_auto import make_rule as auto_rule
from stac_brax.algos.beta_bandit import make_rule as bandit_rule
from stac_brax.algos.common import build_agent, shared_hparams, soft_policy_loss
from stac_brax.networks import GaussianCritic, TanhGaussianPolicy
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


# --beta NAME -> make_rule(cfg) -> HparamRule: the rules that move beta during training (the
# names and their flags are config.BETA_RULES and each flag's option(rule=NAME)).
BETA_RULES = {"auto": auto_rule, "bandit": bandit_rule}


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


def pessimistic_value(mu, sigma, beta):
    """The value STAC's policy maximises (eq. 18): mu - beta sigma."""
    return mu - beta * sigma


def policy_objective(log_prob, mu, sigma, beta, alpha):
    """Eq. 18 as a loss to minimise: mean of alpha log pi(a|s) - (mu - beta sigma)."""
    return soft_policy_loss(log_prob, pessimistic_value(mu, sigma, beta), alpha)


# -- Algorithm 1, on the shared update skeleton ------------------------------------

def make_stac(cfg, obs_size: int, action_size: int) -> Agent:
    """Builds STAC for a resolved :class:`stac_brax.config.Config`."""
    hidden = tuple(cfg.hidden)
    policy = TanhGaussianPolicy(action_size=action_size, widths=hidden, dropout_rate=cfg.dropout)
    critic = GaussianCritic(widths=hidden, dropout_rate=cfg.dropout)
    target_deterministic = not cfg.target_dropout

    def networks(hp):
        """Policy and critic with the run's dropout rate: traced, or none at all."""
        if hp is None or hp.dropout is None:
            return policy, critic
        return policy.clone(dropout_rate=hp.dropout), critic.clone(dropout_rate=hp.dropout)

    def bellman_target(state: TrainState, batch: Transition, next_action, next_log_prob, dropout_key, hp):
        """Eq. 15 for a batch (b,): the lagged critic at a' ~ pi(.|s')."""
        next_mu, next_sigma = networks(hp)[1].apply(
            state.target_critic_params, batch.next_obs, next_action,
            deterministic=target_deterministic, rngs={"dropout": dropout_key},
        )
        return pessimistic_td_target(batch.reward, batch.terminated, next_mu, next_sigma, next_log_prob,
                                     hp.gamma, hp.beta, jnp.exp(state.log_alpha))

    def critic_loss(pred, target):
        """Eq. 17 on the critic's (mu, sigma)."""
        mu, sigma = pred
        return gaussian_nll(mu, sigma, target)

    def policy_value(state: TrainState, pred, hp):
        """Eq. 18's value: mu - beta sigma of the updated critic."""
        mu, sigma = pred
        return pessimistic_value(mu, sigma, hp.beta)

    hparams = STACHyperparams(
        **shared_hparams(cfg),
        # --beta auto or bandit: where its rule starts; the rule then moves it.
        beta=jnp.asarray(cfg.initial_beta, jnp.float32),
        dropout=jnp.asarray(cfg.dropout, jnp.float32) if cfg.dropout > 0 else None,
    )
    rule = BETA_RULES[cfg.beta](cfg) if isinstance(cfg.beta, str) else None
    # Monte-Carlo dropout in the policy too, when acting and in the update; the networks are
    # initialised from the init key itself.
    return build_agent(cfg, obs_size, action_size, critic=critic, bellman_target=bellman_target,
                       critic_loss=critic_loss, policy_value=policy_value, critic_summary=lambda pred: pred,
                       hparams=hparams, policy=policy, networks=networks, policy_dropout=True,
                       split_init_key=False, rule=rule)
