"""Adaptive pessimism (``--beta auto``): beta learned online from the critic's measured bias.

STAC's pessimism beta (``mu - beta*sigma`` in the TD target, eq. 15, and the
policy objective, eq. 18) is the paper's most sensitive hyperparameter: too
little leaves overestimation, too much buries the critic in underestimation
(paper, section 6.1), and its conclusion asks for "a grounded method to adjust
the pessimism level" ("Adaptive Pessimism"). This module is that rule, after
ACC (Dorka et al. 2022, "Adaptively Calibrated Critic Estimates for Deep
Reinforcement Learning", arXiv 2111.12673), which tunes TQC's number of dropped
quantiles d from the gap between the critic and the realised returns of the
most recent episodes. Every piece is a pure, jittable function of device arrays
with static shapes, so it runs inside the compiled training loop (no host round
trip).

ACC, as its official code does it (github:Nicolinho/ACC at ba4417f; file:line
citations are to that commit):

- every >= 1000 transitions (at the next episode end), once 25,000 were
  collected (main.py:107-121, :195-197),
- over the finished episodes of (about) the last 5000 transitions
  (main.py:129-141), mean R of the discounted Monte-Carlo return-to-go
  (main.py:116-119) and mean Q of the current critic at the stored (s, a)
  (trainer.py:119),
- ma <- 0.95 ma + 0.05 |mean R - mean Q|, initialised to the first
  |mean R - mean Q| (trainer.py:122-127),
- d <- clip(d - 0.1 (mean R - mean Q) / ma, 0, 5), d starting at 2.5
  (trainer.py:129-134, main.py:200-205).

ACC cuts the returns of time-limited episodes at the limit without a
bootstrap (main.py:112-119; its TD target does bootstrap there, trainer.py:78)
and leaves the entropy out of R although TQC's critic is a soft Q.

Here, for STAC:

1. **Bias** = mean mu(s_t, a_t) - mean R_t over the counted steps of the
   window (:func:`measure_bias`). mu is the critic's mean with dropout off (the
   agent's ``critic_value``), not ``mu - beta*sigma``: ``-beta*sigma`` is the
   control itself, and measuring it would let beta "fix" the bias without the
   critic changing (the loop would settle where mu overestimates by beta*sigma).
   This is ACC's choice (the mean of all atoms, not the truncated ones) and the
   paper's Figure 6 / ``value_error`` quantity, so a run with ``--beta auto``
   drives the logged ``value_error`` toward 0.
2. **Soft return**, matching ``eval_rollouts.discounted_soft_returns``
   (:func:`soft_returns_to_go`): R_t = r_t + gamma (R_{t+1} - alpha logp_{t+1})
   inside an episode. STAC's mu is a soft Q value (eq. 15 carries
   ``- alpha log pi``), so a hard return as in ACC would read the discounted
   entropy bonus as critic bias. logp is the behaviour policy's log pi(a|s)
   stored at collection time (``Transition.log_prob``; the acting sample's own
   log-prob, with the dropout mask it acted with: ``Agent.sample``): with a ~ pi_behaviour,
   -logp is an unbiased sample of its entropy, where re-scoring old actions
   under today's policy would give a cross-entropy, biased up. alpha is
   today's temperature (the one in today's critic targets).
3. **Episode ends.** A step counts only if its episode ends inside the window:
   by termination (no bootstrap) or by the time limit (``Transition.truncated``),
   where R is bootstrapped with the critic's soft value at the stored true s':
   ``mu(s', a') - alpha log pi(a'|s')``, a' ~ pi with its own log-prob (the
   agent's ``sample``, dropout as in acting), mu with dropout off, *without* ``-beta*sigma``, for the
   reason of 1. (a pessimistic bootstrap would lower R by gamma^k beta sigma,
   which reads as overestimation and raises beta further: positive feedback).
   Unlike ACC's cut returns, this removes the time-limit bias (about
   mean_t gamma^(L-t) ~ 10% of the value for L = 1000, gamma = 0.99) at the
   cost of shrinking the measured bias by about the same fraction (the
   bootstrap shares the critic's error), which keeps its sign. Steps whose
   episode is still running at the window's end are excluded.
4. **Window** (``AdaptiveBetaConfig.window``, in transitions): the last
   K = window / num_envs vector steps, read from the ring buffer
   (:func:`recent_window`). ACC's 5000 transitions come from one env; with
   16 envs a 1000-step episode spans 1000 vector steps = 16,000 transitions,
   so 5000 transitions would hold no complete episode of any env on tasks that
   only end by the time limit (HalfCheetah, trained Ant/Humanoid/Walker), and
   there all 16 envs stay in phase (they start together and never terminate).
   With K = L (one episode length) an env's counted steps run from the window
   start to its one episode end, anywhere in the window: sometimes a handful of
   bootstrap-dominated last steps. The default K = 2 L (``make_config``:
   32,000 transitions for 16 envs and L = 1000) always holds at least one
   whole episode per env plus a tail of the one before, so the measurement no
   longer depends on the episodes' phase, like ``value_error``'s per-episode
   mean. The price is staleness: the oldest counted row is 2 L n transitions
   (updates, at UTD 1) old, against ACC's ~6000. Tasks with early terminations
   (Hopper, Walker early on) fill the same window with many short episodes.
5. **Controller** (:func:`controller_step`), ACC's normalised step with the
   sign for a beta that *raises* pessimism: beta <- clip(beta + eta
   (mean mu - mean R) / ma, 0, beta_max), ma as ACC (coefficient 0.05,
   initialised to the first |bias|); no change, not even to ma, when no step
   counted (or the bias is not finite). The floor 0 forbids optimism (as ACC's
   d >= 0; the paper's section 6.1: "near-neutral but not optimistic").
6. **Constants** (:class:`AdaptiveBetaConfig`; the start is ``--beta_auto_start``): beta starts at 0.5, the middle
   of Table 5's tuned values (0 to 1; also ``config.DEFAULT_BETA``), the same
   for every env as ACC's d = 2.5 is; ``beta_max`` 2, twice Table 5's largest
   (Humanoid, InvertedDoublePendulum: 1), mu - 2 sigma being very pessimistic
   already; adjust every 1000 transitions (ACC's 1000) once
   ``start_steps + window`` were collected, so the first window holds no
   warm-up rows of uniform random actions (ACC: 25,000). ``eta`` = 0.01:
   |bias| / ma is ~1 in steady state (at most 1/0.05 = 20 in one step), so
   beta moves ~0.01 per 1000 transitions, 0.5% of its range, where ACC's d
   moves 0.1 of 5 (2%). The slower rate is for the 5x longer measurement lag
   (mean age of a counted row ~ window/2 = 16,000 transitions against ACC's
   ~3000): per window beta moves ~0.32 (16% of its range), ACC's d ~0.6 per
   its window (12%), a comparable gain per loop delay, which is what sets an
   integrating controller's overshoot. From 0.5, beta can reach 0 in 50
   adjustments (50k transitions) and traverse [0, 2] within a 300k run.
7. **Falling more slowly than rising** (``down``, ``--beta_auto_down``, default
   1): a step that lowers beta is scaled by ``down``. On the three tasks
   measured with the symmetric rule, beta ended below Table 5's
   (InvertedDoublePendulum-v4 0.39 and still falling against 1.0,
   HalfCheetah 0.07 against 0.25; Hopper 0.07-0.39 per seed at 120k against
   0.5). On Hopper it fell from 0.5 to its lowest (0.09-0.22 per seed) within
   15-40k transitions of the first adjustment, 1.5-3.5 times eta per
   adjustment, while the critic lagged fast-rising returns (measured bias
   -5 to -16), and rose again once the bias turned positive.
   ``down`` < 1 makes that descent 1/down times slower and, with measurement
   noise of std s in the bias, moves the equilibrium from zero bias to a
   mean bias of about -0.28 s (down 0.5), -0.55 s (0.25) or -0.9 s (0.1)
   (where E[b+] = down E[b-] for Gaussian b): "near-neutral but not
   optimistic" (paper, section 6.1), not a different target.

How a run uses it (:mod:`stac_brax.algos.beta_auto` declares it as STAC's
hyperparameter rule, which the loop runs; this module changes none of them): make the buffer with
``replay_buffer.init(..., episode_fields=True)`` and store per row
``log_prob`` (``Agent.sample``'s log pi(a|s); ``loop.random_action_log_prob`` for the
warm-up's uniform actions) and ``truncated`` (``info["truncated"]``); keep a
:class:`BetaControlState` next to the train state; after a vector step call :func:`adapt` and put
the returned beta into ``hparams.beta``. Its ``lax.cond`` tests only
``env_steps`` and static numbers, so it stays a real branch under the
runner's vmap over runs (``env_steps`` is unbatched there); an adjustment
costs a critic forward pass over the window (32k rows), about 1% of the
updates between two adjustments.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import flax.struct
import jax
import jax.numpy as jnp

from stac_brax.replay_buffer import ReplayBuffer, Transition

MA_EPS = 1e-8  # ACC's epsilon under the moving average (trainer.py:129)


class AdaptiveBetaConfig(NamedTuple):
    """Static settings of the rule (hashable: a jit static argument or a closure constant).

    ``window``, ``start_after`` and ``every`` count transitions (``env_steps``).
    """

    num_envs: int  # rows per vector step (the loop inserts them in env order)
    window: int  # transitions read back, a multiple of num_envs: K = window // num_envs vector steps
    start_after: int  # no adjustment before this many transitions were collected
    every: int = 1000  # one adjustment per multiple of this many transitions crossed
    eta: float = 0.01  # beta's step per adjustment, times (mean mu - mean R) / ma
    down: float = 1.0  # the fraction of that step taken where it lowers beta (1: ACC's symmetric rule)
    beta_max: float = 2.0  # beta stays in [0, beta_max]
    ma_coef: float = 0.05  # ACC's moving-average coefficient of |bias|
    # Truncated rows bootstrapped per adjustment (a static bound); rows past it,
    # newest kept, leave their episodes uncounted. None: every row of the window.
    max_truncations: Optional[int] = None
    min_count: int = 1  # counted steps needed for an adjustment

    @property
    def num_steps(self) -> int:
        """K, the window in vector steps."""
        return self.window // self.num_envs


def make_config(num_envs: int, episode_length: int, start_steps: int, **overrides) -> AdaptiveBetaConfig:
    """The defaults for a run: a window of two episode lengths of vector steps
    (2 * episode_length * num_envs transitions), adjustments from ``start_steps``
    + window on, and room to bootstrap every time-limit end of the window
    (at most ceil(K / episode_length) per env). ``overrides``: any field."""
    window = overrides.pop("window", 2 * episode_length * num_envs)
    num_steps = window // num_envs
    fields = dict(num_envs=num_envs, window=window, start_after=start_steps + window,
                  max_truncations=num_envs * math.ceil(num_steps / episode_length))
    fields.update(overrides)
    return AdaptiveBetaConfig(**fields)


def for_run(run_cfg) -> AdaptiveBetaConfig:
    """The rule's settings for a resolved run config (``stac_brax.config.Config``): its
    ``--beta_auto_start``, ``--beta_auto_rate``, ``--beta_auto_down``, ``--beta_auto_max`` and
    ``--beta_auto_window``."""
    window = {"window": run_cfg.beta_auto_window} if run_cfg.beta_auto_window else {}
    return make_config(run_cfg.num_envs, run_cfg.episode_length, run_cfg.start_steps, eta=run_cfg.beta_auto_rate,
                       down=run_cfg.beta_auto_down, beta_max=run_cfg.beta_auto_max, **window)


# -- the controller's state ------------------------------------------------------

@flax.struct.dataclass
class BetaControlState:
    """ACC's running normaliser and bookkeeping; beta itself lives in ``hparams.beta``."""

    ma: jax.Array  # float32 (), moving average of |mean mu - mean R|
    initialised: jax.Array  # bool (), whether ma holds a measurement
    num_adjustments: jax.Array  # int32 (), adjustments made so far
    # The measurement of the latest adjustment (zeros before the first), for the logs.
    bias: jax.Array  # float32 (), mean mu - mean R
    mean_mu: jax.Array  # float32 ()
    mean_return: jax.Array  # float32 ()
    count: jax.Array  # float32 (), steps counted


def init_control_state() -> BetaControlState:
    zero = jnp.zeros((), jnp.float32)
    return BetaControlState(ma=zero, initialised=jnp.zeros((), jnp.bool_), num_adjustments=jnp.zeros((), jnp.int32),
                            bias=zero, mean_mu=zero, mean_return=zero, count=zero)


# -- reading the window ------------------------------------------------------------

def window_rows(ptr, capacity: int, num_envs: int, num_steps: int) -> jax.Array:
    """Buffer rows of the last ``num_steps`` vector steps, time-major (K, n), oldest first.

    Each vector step inserted ``num_envs`` rows in env order at ptr..ptr+n-1
    (mod capacity), so step t of the window (t = K-1 the newest) env e is row
    (ptr - (K - t) n + e) mod capacity, whatever capacity % n is; valid while
    K n <= the buffer's size.
    """
    t = jnp.arange(num_steps, dtype=jnp.int32)[:, None]
    e = jnp.arange(num_envs, dtype=jnp.int32)[None, :]
    return jnp.remainder(ptr - (num_steps - t) * num_envs + e, capacity)


def window_filled(size, num_envs: int, num_steps: int) -> jax.Array:
    """(K, n) bool: whether the row of :func:`window_rows` was ever written (it is among
    the last ``size`` rows inserted)."""
    t = jnp.arange(num_steps, dtype=jnp.int32)[:, None]
    e = jnp.arange(num_envs, dtype=jnp.int32)[None, :]
    return (num_steps - t) * num_envs - e <= size


def recent_window(buffer: ReplayBuffer, num_envs: int, num_steps: int) -> Transition:
    """The last ``num_steps`` vector steps as a Transition of (K, n, ...) arrays, oldest first."""
    rows = window_rows(buffer.ptr, buffer.capacity, num_envs, num_steps)
    return jax.tree_util.tree_map(lambda store: store[rows], buffer.data)


# -- returns --------------------------------------------------------------------------

def soft_returns_to_go(reward, terminated, truncated, log_prob, bootstrap, bootstrap_ok, gamma, alpha,
                       filled=None):
    """Realised soft Q-returns over a window, per env, computed backwards.

    Args (all (K, n), time-major, oldest first):
      reward, log_prob: r_t and the behaviour policy's log pi(a_t|s_t).
      terminated, truncated: 1 where the episode ended at s'_t by the task / the time limit.
      bootstrap: the soft value V(s'_t) where truncated (anything elsewhere);
      bootstrap_ok: whether ``bootstrap`` holds a value there.
      filled: rows that hold data (default all).
    Returns:
      ``(R, counted)``: R_t = r_t where terminated, r_t + gamma V(s'_t) where
      truncated, else r_t + gamma (R_{t+1} - alpha logp_{t+1}) (as
      ``eval_rollouts.discounted_soft_returns``); counted_t whether the episode of
      step t ended inside the window (a truncation without a bootstrap value,
      or an unfilled row, counts as not ended). R is 0 where not counted.
    """
    filled = jnp.ones(reward.shape, bool) if filled is None else filled

    def backward(carry, xs):
        next_ret, next_logp, next_ok = carry
        r, term, trunc, logp, boot, boot_ok, fill = xs
        term, trunc = term > 0.5, trunc > 0.5
        ret = jnp.where(term, r, jnp.where(trunc, r + gamma * boot, r + gamma * (next_ret - alpha * next_logp)))
        ok = jnp.where(term, True, jnp.where(trunc, boot_ok, next_ok)) & fill
        return (ret, logp, ok), (ret, ok)

    zeros = jnp.zeros_like(reward[0])
    init = (zeros, zeros, jnp.zeros(reward.shape[1:], bool))
    xs = (reward, terminated, truncated, log_prob, bootstrap, bootstrap_ok, filled)
    _, (returns, counted) = jax.lax.scan(backward, init, xs, reverse=True)
    return jnp.where(counted, returns, 0.0), counted


def _bootstrap_values(window: Transition, filled, train, agent, hparams, key, alpha, max_truncations):
    """V(s') = mu(s', a') - alpha log pi(a'|s'), a' ~ pi, at the window's truncated rows:
    ``(values (K, n), ok (K, n))``. At most ``max_truncations`` rows (the newest) are evaluated."""
    shape = window.reward.shape
    total = shape[0] * shape[1]
    next_obs = window.next_obs.reshape(total, -1)

    def soft_value(obs):
        action, log_prob = agent.sample(train, obs, key, hparams)  # a' ~ pi as it acts, and its log pi
        mu, _ = agent.critic_value(train, obs, action)
        return mu - alpha * log_prob

    is_trunc = ((window.truncated > 0.5) & filled).reshape(total)
    if max_truncations is None or max_truncations >= total:
        return soft_value(next_obs).reshape(shape), is_trunc.reshape(shape)
    # The newest truncations first: flat index total-1 is the newest step's last env.
    (rev_idx,) = jnp.nonzero(is_trunc[::-1], size=max_truncations, fill_value=0)
    idx = total - 1 - rev_idx
    found = jnp.arange(max_truncations) < jnp.sum(is_trunc)
    target = jnp.where(found, idx, total)  # out of range: dropped by the scatter
    values = jnp.zeros(total, jnp.float32).at[target].set(soft_value(next_obs[idx]), mode="drop")
    ok = jnp.zeros(total, bool).at[target].set(True, mode="drop")
    return values.reshape(shape), ok.reshape(shape)


class BiasMeasurement(NamedTuple):
    """One measurement over the counted steps of the window (scalars)."""

    mean_mu: jax.Array
    mean_return: jax.Array
    bias: jax.Array  # mean_mu - mean_return (0 where count is 0)
    count: jax.Array  # int32, counted steps


def measure_bias(buffer: ReplayBuffer, train, agent, hparams, key, cfg: AdaptiveBetaConfig) -> BiasMeasurement:
    """mean mu(s_t, a_t) - mean R_t over the window's finished episode steps.

    ``agent``: anything with the :class:`~stac_brax.agent.Agent` functions
    ``sample`` and ``critic_value`` (dropout off); ``train`` its train
    state (``log_alpha`` gives alpha); ``hparams`` its hyperparameters (``gamma``;
    the acting dropout rate for a'). The buffer must have the episode fields.
    """
    if not buffer.data.has_episode_fields:
        raise ValueError("adaptive beta needs a replay buffer with log_prob and truncated per row: "
                         "replay_buffer.init(..., episode_fields=True)")
    num_envs, num_steps = cfg.num_envs, cfg.num_steps
    if num_steps * num_envs > buffer.capacity:
        raise ValueError(f"window of {num_steps * num_envs} rows exceeds the buffer's {buffer.capacity}")
    window = recent_window(buffer, num_envs, num_steps)
    filled = window_filled(buffer.size, num_envs, num_steps)
    alpha = jnp.exp(train.log_alpha)
    boot, boot_ok = _bootstrap_values(window, filled, train, agent, hparams, key, alpha, cfg.max_truncations)
    returns, counted = soft_returns_to_go(window.reward, window.terminated, window.truncated, window.log_prob,
                                          boot, boot_ok, hparams.gamma, alpha, filled)
    obs = window.obs.reshape(num_steps * num_envs, -1)
    action = window.action.reshape(num_steps * num_envs, -1)
    mu = agent.critic_value(train, obs, action)[0].reshape(num_steps, num_envs)
    count = jnp.sum(counted).astype(jnp.int32)
    denom = jnp.maximum(count, 1).astype(jnp.float32)
    mean_mu = jnp.sum(jnp.where(counted, mu, 0.0)) / denom
    mean_return = jnp.sum(returns) / denom
    return BiasMeasurement(mean_mu, mean_return, mean_mu - mean_return, count)


# -- the controller ---------------------------------------------------------------------

def controller_step(state: BetaControlState, beta, bias, count, cfg: AdaptiveBetaConfig):
    """ACC's normalised step for beta: ``(state, beta, adjusted)``.

    ma <- (1 - c) ma + c |bias| (|bias| at the first measurement), then
    beta <- clip(beta + eta bias / (ma + 1e-8), 0, beta_max); bias = mean mu -
    mean R, so overestimation raises beta. A step that lowers beta is scaled by
    ``down``. Nothing changes where ``count`` < ``min_count`` or the bias is not
    finite.
    """
    ok = (count >= cfg.min_count) & jnp.isfinite(bias)
    abs_bias = jnp.abs(bias)
    ma = jnp.where(state.initialised, (1.0 - cfg.ma_coef) * state.ma + cfg.ma_coef * abs_bias, abs_bias)
    step = cfg.eta * bias / (ma + MA_EPS)
    step = jnp.where(step < 0, cfg.down * step, step)
    stepped = jnp.clip(beta + step, 0.0, cfg.beta_max)
    new_state = state.replace(
        ma=jnp.where(ok, ma, state.ma).astype(jnp.float32),
        initialised=state.initialised | ok,
        num_adjustments=state.num_adjustments + ok.astype(jnp.int32),
    )
    return new_state, jnp.where(ok, stepped, beta).astype(jnp.result_type(beta)), ok


def is_due(env_steps, num_new, cfg: AdaptiveBetaConfig):
    """Whether the last ``num_new`` transitions (up to ``env_steps``) crossed a multiple of
    ``cfg.every``, at or after ``cfg.start_after``: one adjustment per ``every``
    transitions whatever ``num_new`` is."""
    env_steps = jnp.asarray(env_steps, jnp.int32)
    crossed = (env_steps // cfg.every) > ((env_steps - num_new) // cfg.every)
    return crossed & (env_steps >= cfg.start_after)


def adapt(control_state: BetaControlState, beta, buffer: ReplayBuffer, train, agent, hparams, env_steps, key,
          cfg: AdaptiveBetaConfig):
    """One call per vector step (``cfg.num_envs`` new transitions): measures and adjusts
    when due, else passes through.

    Returns ``(control_state, beta)``; after an adjustment the state holds its
    measurement (``bias`` = mean mu - mean R, ``mean_mu``, ``mean_return``,
    ``count`` of steps counted), which the loop logs. ``key`` draws a' for the
    truncation bootstrap. Jittable; the ``lax.cond`` tests ``env_steps`` alone
    (keep it unbatched under a vmap over runs so that the measurement runs only
    when due).
    """
    beta = jnp.asarray(beta, jnp.float32)

    def run(state, beta):
        m = measure_bias(buffer, train, agent, hparams, key, cfg)
        new_state, new_beta, adjusted = controller_step(state, beta, m.bias, m.count, cfg)
        keep = lambda new, old: jnp.where(adjusted, new, old).astype(jnp.float32)  # the adjustment's measurement
        new_state = new_state.replace(bias=keep(m.bias, state.bias), mean_mu=keep(m.mean_mu, state.mean_mu),
                                      mean_return=keep(m.mean_return, state.mean_return),
                                      count=keep(m.count, state.count))
        return new_state, new_beta

    def skip(state, beta):
        return state, beta

    return jax.lax.cond(is_due(env_steps, cfg.num_envs, cfg), run, skip, control_state, beta)
