"""What every algorithm shares: the update skeleton, SAC's tanh-Gaussian policy, temperature and update order.

Every baseline of the paper's section 6 is a maximum-entropy actor-critic
that differs from SAC only in its critic: how many networks, what they output
(a point value, quantiles, or STAC's Gaussian), the TD target, the critic loss
and the value the policy maximises. :func:`build_agent` takes those pieces and
returns an :class:`~stac_brax.agent.Agent` whose ``update`` runs, like STAC's
Algorithm 1: TD target from the lagged critics -> one critic gradient step ->
one policy step against the updated critics -> one temperature step -> Polyak
averaging. Same networks (``HiddenBlock``), optimisers and Table 4 settings
as STAC, so that the comparison isolates the critic.

The policy has no dropout for the baselines (``cfg.dropout`` goes to their
critics only): SAC, TQC, TOP and REDQ use none, and DroQ puts it in the
Q-functions alone (Hiraoka et al. 2021).
"""

from __future__ import annotations

from typing import Callable

import flax.struct
import jax
import jax.numpy as jnp

from stac_brax.networks import TanhGaussianPolicy, tanh_gaussian_log_prob_pre_tanh, tanh_gaussian_sample
from stac_brax.replay_buffer import Transition
from stac_brax.agent import (UPDATE_METRICS, Agent, HparamRule, TrainState, adam, finish_update, initial_train_fields,
                             optimizer_step)

# The baselines log agent.UPDATE_METRICS, with ``mu`` the mean critic value at the batch's (s, a)
# over critics and quantiles and ``sigma`` their spread (std over critics / atoms), the baselines'
# analogue of STAC's sigma.


@flax.struct.dataclass
class BaselineHyperparams:
    """Traced hyperparameters shared by the baselines (scalars, or arrays when vmapped)."""

    gamma: jax.Array
    polyak: jax.Array
    target_entropy: jax.Array
    critic_lr: jax.Array
    actor_lr: jax.Array
    alpha_lr: jax.Array


# The traced hyperparameters of every algorithm, each the Config field of the same name.
SHARED_HPARAMS = ("gamma", "polyak", "target_entropy", "critic_lr", "actor_lr", "alpha_lr")


def shared_hparams(cfg) -> dict:
    """{name: float32 ()} of :data:`SHARED_HPARAMS` from a resolved config."""
    return {name: jnp.asarray(getattr(cfg, name), jnp.float32) for name in SHARED_HPARAMS}


def baseline_hparams(cfg) -> BaselineHyperparams:
    """The baselines' traced hyperparameters: the shared ones alone."""
    return BaselineHyperparams(**shared_hparams(cfg))


def soft_bellman_target(reward, terminated, next_value, next_log_prob, gamma, alpha):
    """r + gamma (1 - terminated) (next_value - alpha log pi(a'|s')).

    reward, terminated, next_log_prob: (b,); next_value: (b,) or (b, atoms),
    one target per atom then. Only true termination stops the bootstrap.
    """
    if next_value.ndim == 2:
        reward, terminated, next_log_prob = reward[:, None], terminated[:, None], next_log_prob[:, None]
    return reward + gamma * (1.0 - terminated) * (next_value - alpha * next_log_prob)


def quantile_huber_loss(pred, target, kappa: float = 1.0):
    """Quantile Huber loss of ``num_critics`` quantile critics against a shared target set.

    pred: (N, b, M), critic n's M quantiles at fractions tau_m = (2m + 1) / (2M);
    target: (b, K) target atoms (gradient stopped by the caller).
    Returns sum over critics of mean over (batch, m, k) of
    |tau_m - 1[u < 0]| * huber_kappa(u) / kappa, with u = target_k - pred_m
    (Dabney et al. 2018). Summing over critics gives each critic the gradient of
    its own loss, as SAC sums its twin critics' losses.
    """
    num_quantiles = pred.shape[-1]
    tau = (2.0 * jnp.arange(num_quantiles, dtype=pred.dtype) + 1.0) / (2.0 * num_quantiles)
    u = target[None, :, None, :] - pred[..., None]  # (N, b, M, K)
    abs_u = jnp.abs(u)
    huber = jnp.where(abs_u <= kappa, 0.5 * u**2, kappa * (abs_u - 0.5 * kappa))
    weight = jnp.abs(tau[None, None, :, None] - (u < 0).astype(pred.dtype))
    return jnp.sum(jnp.mean(weight * huber / kappa, axis=(1, 2, 3)))


def make_policy(cfg, action_size: int):
    """SAC's tanh-Gaussian policy on the shared hidden block, dropout off."""
    return TanhGaussianPolicy(action_size=action_size, widths=tuple(cfg.hidden), dropout_rate=0.0)


def soft_policy_loss(log_prob, value, alpha):
    """The policy's loss: mean over the batch of alpha log pi(a|s) - value(s, a); (b,) arrays."""
    return jnp.mean(alpha * log_prob - value)


def build_agent(cfg, obs_size: int, action_size: int, *, critic, bellman_target: Callable, critic_loss: Callable,
                policy_value: Callable, critic_summary: Callable, hparams, policy=None, networks: Callable = None,
                policy_dropout: bool = False, split_init_key: bool = True, init_extra: Callable = None,
                metric_names: tuple = UPDATE_METRICS, extra_metrics: Callable = None,
                on_episodes: Callable = None, rule: HparamRule = None, summary_metrics: tuple = ()) -> Agent:
    """An Agent from the algorithm-specific critic pieces: the update skeleton of every algorithm.

    critic: a flax module, ``apply(params, obs, action, deterministic, rngs) -> pred``.
    bellman_target(state, batch, next_action, next_log_prob, dropout_key, hp) -> (b,) or (b, K),
      built from ``state.target_critic_params`` at a' ~ pi(.|s'); its gradient is stopped here.
    critic_loss(pred, target) -> scalar, ``pred`` from the critic with dropout on.
    policy_value(state, pred, hp) -> (b,), the value the policy maximises from the updated
      critic's ``pred`` at (s, a ~ pi), dropout on.
    critic_summary(pred) -> (mean (b,), spread (b,)): what ``Agent.critic_value`` and the
      logged ``mu`` / ``sigma`` report (STAC: its mu and sigma).
    policy: the policy module (default: SAC's, without dropout).
    networks(hp) -> (policy, critic) with the run's traced dropout rate (STAC; default: the
      two modules as given).
    policy_dropout: actions are sampled with the policy's dropout on (STAC's Monte-Carlo
      dropout, in acting and in the update); else from its deterministic forward pass.
    split_init_key: the networks are initialised from a split of the init key, the other
      half going to ``init_extra`` (the baselines); STAC's use the key itself.
    init_extra(key, fields) -> the train state with extra fields (TOP's bandit).
    on_episodes, rule: the Agent's hook and hyperparameter rule (TOP-SAC's bandit; STAC's
      --beta auto / bandit). summary_metrics: kept in the summary as final_<name>, with the
      rule's own.
    """
    policy = make_policy(cfg, action_size) if policy is None else policy
    networks = (lambda hp: (policy, critic)) if networks is None else networks
    actor_opt = critic_opt = alpha_opt = adam()

    def init(key):
        k_fields, k_extra = jax.random.split(key) if split_init_key else (key, None)
        fields = initial_train_fields(k_fields, policy, critic, actor_opt, critic_opt, alpha_opt,
                                      cfg.init_alpha, obs_size, action_size)
        if init_extra is None:
            return TrainState(**fields)
        return init_extra(k_extra, fields)

    def sample_action(actor_params, obs, key, hp):
        """(action, log pi(action|obs)) as the agent acts: (n, act_dim), (n,)."""
        if policy_dropout:
            k_drop, k_noise = jax.random.split(key)
            mean, log_std = networks(hp)[0].apply(actor_params, obs, deterministic=False, rngs={"dropout": k_drop})
            return tanh_gaussian_sample(mean, log_std, k_noise)
        mean, log_std = policy.apply(actor_params, obs, deterministic=True)
        return tanh_gaussian_sample(mean, log_std, key)

    def act(state, obs, key, deterministic: bool = False, hparams=None):
        if deterministic:
            mean, _ = policy.apply(state.actor_params, obs, deterministic=True)
            return jnp.tanh(mean)
        return sample_action(state.actor_params, obs, key, hparams)[0]

    def sample(state, obs, key, hparams):
        return sample_action(state.actor_params, obs, key, hparams)

    def log_prob(state, obs, action):
        mean, log_std = policy.apply(state.actor_params, obs, deterministic=True)
        # Clip so that a deterministic tanh(mean) that rounded to +-1 stays finite.
        u = jnp.arctanh(jnp.clip(action, -1.0 + 1e-6, 1.0 - 1e-6))
        return tanh_gaussian_log_prob_pre_tanh(u, mean, log_std)

    def critic_value(state, obs, action):
        return critic_summary(critic.apply(state.critic_params, obs, action, deterministic=True))

    def td_target(state, batch: Transition, next_action_key, target_dropout_key, hp):
        next_action, next_log_prob = sample_action(state.actor_params, batch.next_obs, next_action_key, hp)
        target = bellman_target(state, batch, next_action, next_log_prob, target_dropout_key, hp)
        return jax.lax.stop_gradient(target)

    def update(state, batch: Transition, key, hp):
        k_next, k_target, k_critic, k_actor, k_actor_critic = jax.random.split(key, 5)
        alpha = jnp.exp(state.log_alpha)
        target = td_target(state, batch, k_next, k_target, hp)
        critic_ = networks(hp)[1]

        def critic_loss_fn(params):
            pred = critic_.apply(params, batch.obs, batch.action, deterministic=False, rngs={"dropout": k_critic})
            return critic_loss(pred, target), pred

        (loss_c, pred), grads = jax.value_and_grad(critic_loss_fn, has_aux=True)(state.critic_params)
        critic_params, critic_opt_state = optimizer_step(critic_opt, grads, state.critic_opt_state,
                                                         state.critic_params, hp.critic_lr)

        # Policy improvement against the freshly updated critic (Algorithm 1's order).
        def actor_loss_fn(params):
            action, logp = sample_action(params, batch.obs, k_actor, hp)
            q_pred = critic_.apply(critic_params, batch.obs, action, deterministic=False,
                                   rngs={"dropout": k_actor_critic})
            return soft_policy_loss(logp, policy_value(state, q_pred, hp), alpha), logp

        (loss_a, logp), grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(state.actor_params)
        actor_params, actor_opt_state = optimizer_step(actor_opt, grads, state.actor_opt_state, state.actor_params,
                                                       hp.actor_lr)
        new_state, loss_alpha = finish_update(state, alpha_opt, hp, critic_params=critic_params,
                                              critic_opt_state=critic_opt_state, actor_params=actor_params,
                                              actor_opt_state=actor_opt_state, log_prob=logp)
        mean, spread = critic_summary(pred)
        metrics = {
            "critic_loss": loss_c,
            "actor_loss": loss_a,
            "alpha_loss": loss_alpha,
            "mu": jnp.mean(mean),
            "sigma": jnp.mean(spread),
            "td_target": jnp.mean(target),
            "entropy": -jnp.mean(logp),
            "alpha": alpha,
        }
        if extra_metrics is not None:
            metrics.update(extra_metrics(state))
        return new_state, metrics

    return Agent(init=init, act=act, update=update, critic_value=critic_value, log_prob=log_prob,
                 td_target=td_target, hparams=hparams, metric_names=metric_names, on_episodes=on_episodes,
                 sample=sample, rule=rule,
                 summary_metrics=tuple(summary_metrics) + (rule.summary_metrics if rule is not None else ()))
