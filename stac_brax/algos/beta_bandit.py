"""``--beta bandit``: STAC's beta chosen among ``--beta_bandit_arms`` by TOP's bandit, as an agent part.

The bandit (:mod:`stac_brax.bandit`, TOP's exponential weights) is fed the return of
every training episode as it ends, and beta is set to the arm it draws next; this file
declares what that adds to a run (:class:`~stac_brax.agent.HparamRule`): the bandit's
state, its first draw and its metrics.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stac_brax import bandit
from stac_brax.agent import HparamRule

BANDIT_KEY_TAG = 0x62616E64  # the bandit's key: fold_in(run key, this) ("band")


def make_rule(cfg) -> HparamRule:
    """The rule for a resolved config: a bandit over ``cfg.beta_bandit_arms``."""
    arms = tuple(cfg.beta_bandit_arms)

    def beta_of(b: bandit.BanditState):
        """The beta of the arm in use, float32 ()."""
        return jnp.asarray(arms, jnp.float32)[b.arm]

    def init(key, hparams):
        # Folded in, so that the other draws stay those of a run without it; with a tag far from
        # small integers, since fold_in(key, i) equals split(key, n)[i] under partitionable threefry.
        b = bandit.init_bandit(jax.random.fold_in(key, BANDIT_KEY_TAG), len(arms))
        return b, hparams.replace(beta=beta_of(b))

    def step(b, hparams, s):
        # The next vector step acts and updates with the newly drawn arm's beta.
        b = bandit.bandit_on_episodes(b, s.env_state.info["last_return"], s.env_state.done)
        return b, hparams.replace(beta=beta_of(b))

    def metrics(b, hparams):
        """Current beta, the beta expected under the arm probabilities (what the bandit has come
        to prefer; beta itself jumps between arms) and the episodes it has been fed."""
        probs = jax.nn.softmax(b.log_weights)
        return {"beta": jnp.asarray(hparams.beta, jnp.float32),
                "beta_expected": jnp.sum(probs * jnp.asarray(arms, jnp.float32)),
                "beta_bandit_feedbacks": b.num_feedback.astype(jnp.float32)}

    return HparamRule(init=init, step=step, metrics=metrics, summary_metrics=("beta", "beta_expected"))
