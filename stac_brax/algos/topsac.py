"""TOP-SAC: Tactical Optimism and Pessimism (Moskovitz et al. 2021) with SAC's policy.

Two quantile critics Z_1, Z_2 (M = 25 quantiles each). Per quantile m, their
mean and spread give a belief with optimism beta:

    mu_m = (z_1m + z_2m) / 2,   sigma_m = sqrt((z_1m - mu_m)^2 + (z_2m - mu_m)^2) = |z_1m - z_2m| / sqrt(2),
    belief_m(s, a) = mu_m + beta sigma_m.

TD target per quantile, from the lagged critics at a' ~ pi(.|s'):

    y_m = r + gamma (1 - terminated) (belief_m(s', a') - alpha log pi(a'|s')),

both critics fit the M target atoms by the quantile Huber loss; the policy
maximises mean_m belief_m(s, a) - alpha log pi (the paper's TOPSAC: TOP with
SAC's maximum-entropy policy in place of TD3's).

beta is chosen by an exponential-weights bandit over the arms [-1, -0.5, 0]
(Table 4), re-drawn after each round of ``num_envs`` finished training episodes
(after each episode with one env, as in TOP) and fed with the change in mean
episode return since the previous round (TOP's ExpWeights: feedback
centred on and scaled by the last ``window`` feedbacks, lr 0.1, decay 0.9).
sigma and the feedback follow TOP's reference code (tedmoskovitz/TOP,
``mujoco/top.py`` and ``train_top_agent.py``): its sigma is the two critics'
squared deviations summed, not averaged, and its first episode's feedback is
that episode's return against a previous return of 0.
The bandit state lives in the train state and is updated inside the compiled
loop by the agent's ``on_episodes`` hook.
"""

from __future__ import annotations

import flax.struct
import jax.numpy as jnp

from stac_brax.agent import UPDATE_METRICS
from stac_brax.algos.common import baseline_hparams, build_agent, quantile_huber_loss
from stac_brax.algos.common import soft_bellman_target
from stac_brax.config import NUM_QUANTILES
from stac_brax.networks import EnsembleCritic
from stac_brax.agent import TrainState
from stac_brax.bandit import BanditState, bandit_on_episodes, init_bandit

TOP_ARMS = (-1.0, -0.5, 0.0)  # optimism beta of each arm (Table 4)
TOP_METRICS = UPDATE_METRICS + ("beta",)


@flax.struct.dataclass
class TOPTrainState(TrainState):
    """SAC's train state plus the bandit."""

    bandit: BanditState = None


def top_belief(z, beta):
    """mu + beta sigma per quantile over the two critics; z: (2, b, M) -> (b, M).

    sigma is TOP's sqrt((z_1 - mu)^2 + (z_2 - mu)^2), written |z_1 - z_2| / sqrt(2):
    equal at every point, but the square root's gradient is 0/0 = NaN where
    the critics agree exactly, which poisons the policy gradient even when beta = 0.
    (TOP adds 1e-4 under the root instead, which biases sigma up by up to 0.01.)
    """
    return 0.5 * (z[0] + z[1]) + beta * jnp.abs(z[0] - z[1]) / jnp.sqrt(2.0)


def make_topsac(cfg, obs_size: int, action_size: int):
    """TOP-SAC: two 25-quantile critics, bandit-chosen optimism in target and policy loss."""
    critic = EnsembleCritic(num_critics=2, num_outputs=NUM_QUANTILES, widths=tuple(cfg.hidden),
                            dropout_rate=cfg.dropout)
    arms = jnp.asarray(TOP_ARMS, jnp.float32)
    target_deterministic = not cfg.target_dropout

    def beta_of(state):
        return arms[state.bandit.arm]

    def init_extra(key, fields):
        return TOPTrainState(**fields, bandit=init_bandit(key, len(TOP_ARMS)))

    def bellman_target(state, batch, next_action, next_log_prob, dropout_key, hp):
        next_z = critic.apply(state.target_critic_params, batch.next_obs, next_action,
                              deterministic=target_deterministic, rngs={"dropout": dropout_key})
        return soft_bellman_target(batch.reward, batch.terminated, top_belief(next_z, beta_of(state)),
                                   next_log_prob, hp.gamma, jnp.exp(state.log_alpha))  # (b, M)

    def policy_value(state, pred, hp):
        return jnp.mean(top_belief(pred, beta_of(state)), axis=-1)

    def critic_summary(pred):
        atoms = jnp.transpose(pred, (1, 0, 2)).reshape(pred.shape[1], -1)
        return jnp.mean(atoms, axis=-1), jnp.std(atoms, axis=-1)

    def on_episodes(state, episode_returns, done):
        # A round per num_envs ended episodes: one arm for about an episode's duration, as TOP's one env.
        return state.replace(bandit=bandit_on_episodes(state.bandit, episode_returns, done, round_size=cfg.num_envs))

    return build_agent(cfg, obs_size, action_size, critic=critic, bellman_target=bellman_target,
                       critic_loss=quantile_huber_loss, policy_value=policy_value, critic_summary=critic_summary,
                       hparams=baseline_hparams(cfg), init_extra=init_extra, metric_names=TOP_METRICS,
                       extra_metrics=lambda state: {"beta": beta_of(state)}, on_episodes=on_episodes,
                       summary_metrics=("beta",))
