"""``--beta auto``: STAC's beta moved online by the critic's measured bias, as an agent part.

The rule itself (the bias of mu against soft Monte-Carlo returns of the buffer's
recent finished episodes, and ACC's normalised step on beta) is
:mod:`stac_brax.adaptive_beta`; this file declares what it adds to a run
(:class:`~stac_brax.agent.HparamRule`): the controller's state, the buffer's
episode fields, a key per vector step for the truncation bootstrap, and its metrics.
"""

from __future__ import annotations

import jax.numpy as jnp

from stac_brax import adaptive_beta
from stac_brax.agent import HparamRule

# Per chunk: beta after the chunk, adjustments so far, and the latest adjustment's measurement.
METRICS = ("beta", "beta_adjustments", "beta_bias", "beta_mu", "beta_return", "beta_bias_steps", "beta_bias_ma")


def make_rule(cfg) -> HparamRule:
    """The rule for a resolved config, with its ``--beta_auto_*`` settings."""
    settings = adaptive_beta.for_run(cfg)

    def init(key, hparams):
        return adaptive_beta.init_control_state(), hparams  # beta starts at --beta_auto_start

    def step(control, hparams, s):
        control, beta = adaptive_beta.adapt(control, hparams.beta, s.buffer, s.train, s.agent, hparams,
                                            s.env_steps, s.key, settings)
        return control, hparams.replace(beta=beta)

    def metrics(control, hparams):
        values = (hparams.beta, control.num_adjustments, control.bias, control.mean_mu, control.mean_return,
                  control.count, control.ma)
        return {name: jnp.asarray(v, jnp.float32) for name, v in zip(METRICS, values)}

    return HparamRule(init=init, step=step, metrics=metrics, stores_episodes=True, draws_key=True,
                      summary_metrics=("beta",))
