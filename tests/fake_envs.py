"""Tiny pure-JAX envs with the Brax Env API, for exact checks of the wrappers and loop."""

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State


class CounterEnv(Env):
    """obs = [t, x0]: t counts steps, x0 ~ U(0, 1) drawn at reset; reward = action[0].

    Terminates when t reaches ``terminate_at`` (never if None). Counts how often
    its step is traced in ``traces``.
    """

    def __init__(self, terminate_at=None):
        self.terminate_at = terminate_at
        self.traces = 0

    def reset(self, rng):
        x0 = jax.random.uniform(rng, ())
        obs = jnp.stack([jnp.zeros(()), x0])
        zero = jnp.zeros(())
        return State(pipeline_state=None, obs=obs, reward=zero, done=zero, metrics={}, info={})

    def step(self, state, action):
        self.traces += 1
        t = state.obs[0] + 1.0
        obs = jnp.stack([t, state.obs[1]])
        done = jnp.zeros(()) if self.terminate_at is None else (t >= self.terminate_at).astype(jnp.float32)
        return state.replace(obs=obs, reward=action[0], done=done)

    @property
    def observation_size(self):
        return 2

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "none"
