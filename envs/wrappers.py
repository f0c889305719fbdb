"""Episode bookkeeping for Brax-API environments: time limit and auto-reset.

Brax's and MuJoCo Playground's own auto-reset wrappers replace the observation
of a finished episode with a cached first state, which loses the true final
observation (truncated episodes then bootstrap from the wrong state) and makes
every episode start from the same initial state. This wrapper avoids both:
the true last observation is kept in ``info["next_obs"]`` and every reset draws
a fresh initial state with a fresh key carried in ``info["reset_rng"]``.
"""

from __future__ import annotations

from .quiet_import import brax_envs

brax_envs()  # brax and mujoco.mjx imported quietly, before the imports below

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper


class EpisodeWrapper(Wrapper):
    """Time limit plus auto-reset that keeps termination and truncation apart.

    State ``info`` fields added (per env, shapes for one unbatched env):
      reset_rng    PRNG key, split on every step to draw reset states
      steps        int32 (), steps taken in the current episode
      next_obs     (obs_dim,), observation reached by the last step, *before*
                   any reset: the s' to store in the replay buffer
      terminated   float32 (), 1 when the task ended the episode (bootstrap 0)
      truncated    float32 (), 1 when the time limit ended it (still bootstraps)
      episode_return  float32 (), return of the running episode
      last_return  float32 (), return of the last finished episode
      last_length  int32 (), length of the last finished episode
    ``state.done`` is terminated or truncated; ``state.obs`` is already the
    first observation of the next episode where done is 1.
    """

    def __init__(self, env: Env, episode_length: int = 1000):
        super().__init__(env)
        if episode_length <= 0:
            raise ValueError(f"episode_length must be positive, got {episode_length}")
        self.episode_length = int(episode_length)
        self._observation_size = None

    @property
    def observation_size(self) -> int:
        # Brax computes this by running reset op by op (~17 s for an MJX model on
        # CPU); an abstract trace gives the same shape in a fraction of that.
        if self._observation_size is None:
            obs = jax.eval_shape(self.env.reset, jax.random.key(0)).obs
            self._observation_size = int(obs.shape[-1])
        return self._observation_size

    def reset(self, rng: jax.Array) -> State:
        rng, reset_rng = jax.random.split(rng)
        state = self.env.reset(reset_rng)
        zero = jnp.zeros((), jnp.float32)
        info = dict(state.info)
        info.update(
            reset_rng=rng,
            steps=jnp.zeros((), jnp.int32),
            next_obs=state.obs,
            terminated=zero,
            truncated=zero,
            episode_return=zero,
            last_return=zero,
            last_length=jnp.zeros((), jnp.int32),
        )
        return state.replace(info=info, done=zero)

    def step(self, state: State, action: jax.Array) -> State:
        stepped, reset_rng = self._advance(state, action)
        return self._start_where_done(stepped, self.env.reset(reset_rng))

    def batch_reset(self, rng: jax.Array) -> State:
        """:meth:`reset` for keys (B,): a State with leading axis B."""
        return jax.vmap(self.reset)(rng)

    def batch_step(self, state: State, action: jax.Array) -> State:
        """:meth:`step` for a batch (leading axis B on state and action (B, action_size)).

        Bit for bit ``jax.vmap(step)``, but the fresh initial states (one
        ``reset``, i.e. an ``mjx.forward``, per env) are computed only on vector
        steps where some env finished, behind a ``lax.cond``: most steps end no
        episode, and a vmapped ``step`` would compute and discard B resets on
        every one of them. (Under a further vmap, e.g. over seeds, the cond
        becomes a select and both branches run, as before.)
        """
        stepped, reset_rng = jax.vmap(self._advance)(state, action)

        def start_where_done(stepped):
            return jax.vmap(self._start_where_done)(stepped, jax.vmap(self.env.reset)(reset_rng))

        return jax.lax.cond(jnp.any(stepped.done > 0.5), start_where_done, lambda s: s, stepped)

    def _advance(self, state: State, action: jax.Array):
        """The inner step and the episode bookkeeping; ``(stepped, reset_rng)``.

        ``stepped`` is the returned State except that where done, ``obs``,
        ``pipeline_state`` and the inner env's info are still the finished
        episode's: :meth:`_start_where_done` swaps in a reset drawn from
        ``reset_rng``.
        """
        rng, reset_rng = jax.random.split(state.info["reset_rng"])
        inner_info = {k: v for k, v in state.info.items() if k not in _OWN_KEYS}
        stepped = self.env.step(state.replace(info=inner_info), action)

        steps = state.info["steps"] + 1
        # Inner envs report done as a float; compare, never branch.
        terminated = (stepped.done > 0.5).astype(jnp.float32)
        truncated = ((steps >= self.episode_length) & (terminated < 0.5)).astype(jnp.float32)
        done = jnp.maximum(terminated, truncated)
        is_done = done > 0.5
        episode_return = state.info["episode_return"] + stepped.reward
        info = dict(stepped.info)
        info.update(
            reset_rng=rng,
            steps=jnp.where(is_done, 0, steps).astype(jnp.int32),
            next_obs=stepped.obs,
            terminated=terminated,
            truncated=truncated,
            episode_return=jnp.where(is_done, 0.0, episode_return),
            last_return=jnp.where(is_done, episode_return, state.info["last_return"]),
            last_length=jnp.where(is_done, steps, state.info["last_length"]).astype(jnp.int32),
        )
        return stepped.replace(done=done, info=info), reset_rng

    @staticmethod
    def _start_where_done(stepped: State, fresh: State) -> State:
        """Where ``stepped.done``: the fresh episode's obs, physics state and inner info."""
        is_done = stepped.done > 0.5

        def pick(new, old):
            return jnp.where(is_done, new, old)

        info = dict(stepped.info)
        for key in fresh.info:
            if key in info and key not in _OWN_KEYS:
                info[key] = jax.tree_util.tree_map(pick, fresh.info[key], info[key])
        return stepped.replace(
            pipeline_state=jax.tree_util.tree_map(pick, fresh.pipeline_state, stepped.pipeline_state),
            obs=jnp.where(is_done, fresh.obs, stepped.obs),
            info=info,
        )


_OWN_KEYS = frozenset(
    ["reset_rng", "steps", "next_obs", "terminated", "truncated", "episode_return", "last_return", "last_length"]
)
