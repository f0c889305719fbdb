"""Compiled evaluation: episode returns and the critic's value-estimation error.

``make_evaluate(cfg, env, agent)`` returns ``evaluate(train_state, key)`` that
runs ``cfg.eval_episodes`` fresh envs for one episode each (up to
``cfg.episode_length`` steps, one ``lax.scan``) and returns:

- ``eval_return`` / ``eval_return_std``: mean and std of episode returns,
- ``eval_length``: mean episode length,
- ``value_error``: the paper's estimation error (Figure 6): at each visited
  (s_t, a_t) the critic's mean mu(s_t, a_t) minus the realised discounted soft
  return G_t = r_t + gamma (G_{t+1} - alpha log pi(a_{t+1}|s_{t+1})), averaged
  over the steps of an episode, then over episodes. Subtracting
  alpha log pi(a_t|s_t) from both sides gives the same number for the soft
  state value, so this is also V(s_t) minus the realised soft return from s_t.
  Returns of time-limited episodes are cut at the limit (no bootstrap), which
  makes the last ~1/(1-gamma) steps look overestimated; ``value_error_start``
  reports the error at t = 0 alone, the paper's "beginning of episodes".
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stac_brax.stac import Agent, TrainState

EVAL_METRICS = ("eval_return", "eval_return_std", "eval_length", "value_error", "value_error_start")


def discounted_soft_returns(rewards, log_probs, alive, gamma, alpha):
    """Realised soft Q-returns of one batch of episodes, computed backwards.

    Args:
      rewards, log_probs, alive: (T, n); alive[t] = 1 while step t belongs to
        the episode (the step that ends it included).
    Returns:
      G (T, n) with G_t = r_t + gamma * alive_{t+1} * (G_{t+1} - alpha logp_{t+1}).
    """

    def backward(carry, xs):
        next_g, next_logp, next_alive = carry
        r, logp, a = xs
        g = r + gamma * next_alive * (next_g - alpha * next_logp)
        return (g, logp, a), g

    zeros = jnp.zeros_like(rewards[0])
    _, returns = jax.lax.scan(backward, (zeros, zeros, zeros), (rewards, log_probs, alive), reverse=True)
    return returns * alive


def make_evaluate(cfg, env, agent: Agent):
    """Builds ``evaluate(train_state, key) -> metrics`` (see module docstring)."""
    n, horizon = cfg.eval_episodes, cfg.episode_length
    deterministic = cfg.eval_deterministic

    def evaluate(train: TrainState, key, hparams):
        k_reset, k_steps = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, n))

        def step(carry, k_act):
            state, alive = carry
            action = agent.act(train, state.obs, k_act, deterministic=deterministic)
            mu, _ = agent.critic_value(train, state.obs, action)
            log_prob = agent.log_prob(train, state.obs, action)
            next_state = jax.vmap(env.step)(state, action)
            out = (next_state.reward, log_prob, mu, alive)
            # After its first done an env auto-resets; masking drops that tail.
            return (next_state, alive * (1.0 - next_state.done)), out

        _, (rewards, log_probs, mus, alive) = jax.lax.scan(
            step, (state, jnp.ones((n,), jnp.float32)), jax.random.split(k_steps, horizon)
        )
        alpha = jnp.exp(train.log_alpha)
        returns = discounted_soft_returns(rewards, log_probs, alive, hparams.gamma, alpha)
        lengths = jnp.sum(alive, axis=0)
        episode_returns = jnp.sum(rewards * alive, axis=0)
        per_episode_error = jnp.sum((mus - returns) * alive, axis=0) / jnp.maximum(lengths, 1.0)
        return {
            "eval_return": jnp.mean(episode_returns),
            "eval_return_std": jnp.std(episode_returns),
            "eval_length": jnp.mean(lengths),
            "value_error": jnp.mean(per_episode_error),
            "value_error_start": jnp.mean(mus[0] - returns[0]),
        }

    return evaluate
