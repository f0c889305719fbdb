"""Networks of the paper's Appendix D (Figures 17-18).

Both nets share the hidden block [Linear(width), Dropout, LayerNorm, ReLU] x depth.
Dropout is Monte-Carlo dropout: it stays on whenever ``deterministic=False``,
which is every training phase (acting, TD target, critic and policy updates).
Pass ``rngs={"dropout": key}`` to ``apply`` when dropout is on.
"""

from __future__ import annotations

from typing import Sequence, Union

import flax.linen as nn
import jax
import jax.numpy as jnp

from stac_brax import threefry

# A floor keeps the NLL finite when the critic becomes very confident; it is
# far below any return scale, so it only matters numerically.
SIGMA_FLOOR = 1e-4
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


class MCDropout(nn.Module):
    """Inverted dropout whose rate may be a traced array (a swept hyperparameter).

    ``flax.linen.Dropout`` needs a Python float rate; this one draws the same
    Bernoulli keep-mask from the ``dropout`` rng (through :mod:`stac_brax.threefry`:
    ``jax.random.bernoulli``'s bits, cheaper on CPU) and scales kept units by
    1/(1-rate). A Python-float rate of 0 skips the mask; a traced rate of 0
    keeps every unit exactly (x/1).
    """

    rate: Union[float, jax.Array]

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool) -> jax.Array:
        if deterministic or (isinstance(self.rate, (int, float)) and self.rate == 0.0):
            return x
        keep = 1.0 - self.rate
        mask = threefry.bernoulli(self.make_rng("dropout"), keep, x.shape)
        return jax.lax.select(mask, x / keep, jnp.zeros_like(x))


class HiddenBlock(nn.Module):
    """[Dense(width), Dropout(rate), LayerNorm, ReLU] for each width."""

    widths: Sequence[int]
    dropout_rate: Union[float, jax.Array]
    use_layer_norm: bool = True

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool) -> jax.Array:
        for i, width in enumerate(self.widths):
            x = nn.Dense(width)(x)
            x = MCDropout(self.dropout_rate, name=f"Dropout_{i}")(x, deterministic=deterministic)
            if self.use_layer_norm:
                x = nn.LayerNorm()(x)
            x = nn.relu(x)
        return x


class GaussianCritic(nn.Module):
    """Q(s, a) -> N(mu, sigma^2).

    Inputs obs (..., obs_dim) and action (..., act_dim); returns mu (...,) and
    sigma (...,) with sigma = softplus(raw) + SIGMA_FLOOR.
    """

    widths: Sequence[int] = (256, 256)
    dropout_rate: float = 0.01
    use_layer_norm: bool = True

    @nn.compact
    def __call__(self, obs, action, deterministic: bool = False):
        x = jnp.concatenate([obs, action], axis=-1)
        x = HiddenBlock(self.widths, self.dropout_rate, self.use_layer_norm)(x, deterministic)
        out = nn.Dense(2)(x)
        mu = out[..., 0]
        sigma = nn.softplus(out[..., 1]) + SIGMA_FLOOR
        return mu, sigma


class TanhGaussianPolicy(nn.Module):
    """pi(a|s) = tanh_# N(mean(s), std(s)^2), actions in [-1, 1]^act_dim.

    Returns the pre-tanh mean and log-std, each (..., act_dim).
    """

    action_size: int
    widths: Sequence[int] = (256, 256)
    dropout_rate: float = 0.01
    use_layer_norm: bool = True

    @nn.compact
    def __call__(self, obs, deterministic: bool = False):
        x = HiddenBlock(self.widths, self.dropout_rate, self.use_layer_norm)(obs, deterministic)
        out = nn.Dense(2 * self.action_size)(x)
        mean, log_std = jnp.split(out, 2, axis=-1)
        log_std = jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)
        return mean, log_std


def tanh_gaussian_sample(mean, log_std, key):
    """Reparameterised sample of tanh_# N(mean, exp(log_std)^2) and its log-prob.

    Args:
      mean, log_std: (..., act_dim) pre-tanh Gaussian parameters.
      key: PRNG key.
    Returns:
      action (..., act_dim) in (-1, 1) and log_prob (...,).
    """
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    return jnp.tanh(u), tanh_gaussian_log_prob_pre_tanh(u, mean, log_std)


def tanh_gaussian_log_prob_pre_tanh(u, mean, log_std):
    """log pi(tanh(u)) for the tanh-squashed Gaussian, summed over the last axis.

    Uses log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), which stays finite
    where tanh(u) rounds to +-1.
    """
    z = (u - mean) * jnp.exp(-log_std)
    gaussian = -0.5 * z**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi)
    log_det = 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return jnp.sum(gaussian - log_det, axis=-1)


class _MemberCritic(nn.Module):
    """One member of :class:`EnsembleCritic`: the shared hidden block, then
    ``num_outputs`` linear heads (1: a point Q-value, M: M quantiles).
    ``deterministic`` is an attribute so that ``nn.vmap`` only maps arrays."""

    widths: Sequence[int]
    dropout_rate: float
    use_layer_norm: bool
    num_outputs: int
    deterministic: bool

    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action], axis=-1)
        x = HiddenBlock(self.widths, self.dropout_rate, self.use_layer_norm)(x, self.deterministic)
        return nn.Dense(self.num_outputs)(x)


class EnsembleCritic(nn.Module):
    """``num_critics`` independent critics evaluated in one vectorised call.

    Every member has the paper's critic body ([Dense, Dropout, LayerNorm, ReLU]
    x depth, Appendix D) with its own parameters (a leading axis of size
    ``num_critics`` on every leaf) and its own dropout masks. Inputs obs
    (..., obs_dim) and action (..., act_dim), shared by all members; returns
    (num_critics, ..., num_outputs). Calling an ensemble built with a smaller
    ``num_critics`` on a slice of the parameters' leading axis evaluates only
    those members (REDQ's in-target subset).
    """

    num_critics: int
    num_outputs: int = 1
    widths: Sequence[int] = (256, 256)
    dropout_rate: float = 0.0
    use_layer_norm: bool = True

    @nn.compact
    def __call__(self, obs, action, deterministic: bool = False):
        members = nn.vmap(
            _MemberCritic,
            variable_axes={"params": 0},
            split_rngs={"params": True, "dropout": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_critics,
        )
        return members(self.widths, self.dropout_rate, self.use_layer_norm, self.num_outputs, deterministic,
                       name="members")(obs, action)
