"""The fused STAC update against a plain two-pass reference computation."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax

from stac_brax.networks import GaussianCritic, TanhGaussianPolicy, tanh_gaussian_log_prob_pre_tanh
from stac_brax.replay_buffer import Transition
from stac_brax.stac import gaussian_nll, make_stac, pessimistic_td_target, policy_objective
from tests.conftest import TINY

OBS, ACT, B = 5, 2, 32
CFG = dataclasses.replace(TINY, dropout=0.0, hidden=(16, 16))  # no dropout: masks cannot differ


def _batch():
    k = jax.random.split(jax.random.key(7), 5)
    return Transition(obs=jax.random.normal(k[0], (B, OBS)), action=jax.random.uniform(k[1], (B, ACT), minval=-1),
                      reward=jax.random.normal(k[2], (B,)), next_obs=jax.random.normal(k[3], (B, OBS)),
                      terminated=(jax.random.uniform(k[4], (B,)) < 0.2).astype(jnp.float32))


def test_update_matches_two_pass_reference():
    agent = make_stac(CFG, OBS, ACT)
    state, batch, key = agent.init(jax.random.key(0)), _batch(), jax.random.key(11)
    new, metrics = jax.jit(agent.update)(state, batch, key, agent.hparams)

    # Reference: the equations written out directly, with the same noise draw.
    policy = TanhGaussianPolicy(action_size=ACT, widths=CFG.hidden, dropout_rate=0.0)
    critic = GaussianCritic(widths=CFG.hidden, dropout_rate=0.0)
    # The update's key use: a' from k_next, a from k_actor, each split into (dropout, noise).
    k_next, _, _, k_actor, _ = jax.random.split(key, 5)
    noise_next = jax.random.normal(jax.random.split(k_next)[1], (B, ACT))
    noise_actor = jax.random.normal(jax.random.split(k_actor)[1], (B, ACT))
    alpha, hp = jnp.exp(state.log_alpha), agent.hparams

    def sample(params, obs, eps):
        mean, log_std = policy.apply(params, obs, deterministic=True)
        u = mean + jnp.exp(log_std) * eps
        return jnp.tanh(u), tanh_gaussian_log_prob_pre_tanh(u, mean, log_std)

    next_a, next_logp = sample(state.actor_params, batch.next_obs, noise_next)
    next_mu, next_sigma = critic.apply(state.target_critic_params, batch.next_obs, next_a, deterministic=True)
    target = pessimistic_td_target(batch.reward, batch.terminated, next_mu, next_sigma, next_logp,
                                   hp.gamma, hp.beta, alpha)
    critic_grads = jax.grad(lambda p: gaussian_nll(*critic.apply(p, batch.obs, batch.action, deterministic=True),
                                                   target))(state.critic_params)
    opt = optax.adam(CFG.critic_lr)
    ref_critic = optax.apply_updates(state.critic_params, opt.update(critic_grads, opt.init(state.critic_params))[0])

    def actor_loss(params):
        a, logp = sample(params, batch.obs, noise_actor)
        mu, sigma = critic.apply(ref_critic, batch.obs, a, deterministic=True)
        return policy_objective(logp, mu, sigma, hp.beta, alpha)

    actor_grads = jax.grad(actor_loss)(state.actor_params)
    opt = optax.adam(CFG.actor_lr)
    ref_actor = optax.apply_updates(state.actor_params, opt.update(actor_grads, opt.init(state.actor_params))[0])

    assert np.isclose(float(metrics["td_target"]), float(jnp.mean(target)), rtol=1e-5)
    for ours, ref in ((new.critic_params, ref_critic), (new.actor_params, ref_actor)):
        for a, b in zip(jax.tree_util.tree_leaves(ours), jax.tree_util.tree_leaves(ref)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
    # Target critic: one Polyak step toward the updated critic.
    for t, c, c_new in zip(jax.tree_util.tree_leaves(new.target_critic_params),
                           jax.tree_util.tree_leaves(state.critic_params), jax.tree_util.tree_leaves(ref_critic)):
        np.testing.assert_allclose(np.asarray(t), 0.995 * np.asarray(c) + 0.005 * np.asarray(c_new), rtol=1e-5,
                                   atol=1e-7)
    assert int(new.num_updates) == 1


def test_repeated_updates_fit_a_fixed_batch():
    agent = make_stac(CFG, OBS, ACT)
    state, batch = agent.init(jax.random.key(0)), _batch()
    step = jax.jit(agent.update)
    losses = []
    for i in range(200):
        state, metrics = step(state, batch, jax.random.key(i), agent.hparams)
        losses.append(float(metrics["critic_loss"]))
    assert np.mean(losses[-20:]) < np.mean(losses[:20]) - 0.5
