"""Any Gymnasium env inside the compiled loop, stepped on the host through a JAX callback.

``make(gym_id)`` returns a :class:`GymBridge`: an env object with the batch API
the loop and evaluation use (``envs.batch_reset`` / ``envs.batch_step`` pick up
its ``batch_reset(keys)`` and ``batch_step(state, actions)``). Each call is one
ordered host callback (:func:`envs.host_call.ordered_host_call`: the semantics
of ``jax.experimental.io_callback(..., ordered=True)`` without its round trip of
the arguments through jax Arrays, ~55 us a call) that steps (or resets) a
pool of B Gymnasium env objects in a plain Python loop, so it runs inside
``jit``, ``lax.scan`` and ``lax.cond`` like any other op. Built for Box2D's
``BipedalWalker-v3`` / ``BipedalWalkerHardcore-v3`` and native MuJoCo
(``Humanoid-v4``...), and works for any registered env with a continuous
(``Box``) action space and a ``Box`` observation space.

The returned State (``brax.envs.base.State``, leading axis B on every leaf,
``pipeline_state`` None) follows :class:`envs.wrappers.EpisodeWrapper`:
``obs`` (B, obs_dim) float32 (float64 observations are cast, images
flattened), ``reward``/``done`` (B,) float32, and ``info`` with exactly its
fields ``reset_rng``, ``steps``, ``next_obs`` (the true s' before any reset),
``terminated``, ``truncated``, ``episode_return``, ``last_return``,
``last_length``; where ``done`` is 1, ``obs`` is already the next episode's
first observation (the callback resets that env).

Time limit: the project's ``episode_length`` (reaching it is truncation). The
Gymnasium env is built with ``gym.make(id, max_episode_steps=episode_length)``,
so its own TimeLimit (BipedalWalker: 1600, Hardcore: 2000, MuJoCo: 1000)
coincides with ours instead of cutting episodes elsewhere; an env that
truncates itself earlier is truncated there too.

Seeding: a batch reset draws one seed per env on the JAX side from its key
(:func:`reset_seeds`); that env's k-th episode is then ``env.reset(seed=
episode_seed(seed, k))``, derived on the host, so a run is a function of its
seed, like an MJX run. (Drawing every step's reset seed on the JAX side, as the
MJX wrapper does with its keys, cost ~60 us per vector step of threefry thunks
here, a quarter of a native Humanoid-v4 step; ``reset_rng`` is therefore only
split at batch resets.) Actions in [-1, 1] are clipped and rescaled to the
action space's bounds (:func:`rescale_action`; an unbounded dimension gets the
clipped action itself).

The JAX state and the host envs must advance together: a bridge state cannot be
rewound (stepping an old state, or a state restored from a checkpoint, raises a
``RuntimeError`` in the callback, which JAX re-raises as a ``JaxRuntimeError``
carrying its message) and one bridge runs one stream of episodes per batch
size. A resume checkpoint therefore carries the host envs too where they are
MuJoCo envs (:meth:`GymBridge.host_state`, :meth:`GymBridge.restore_host_state`),
and a resumed run continues their episodes exactly; other envs (Box2D) cannot
be saved, and a resumed run continues on the fresh envs its init reset
(stac_brax.runner). Every ``batch_reset`` builds a fresh pool of env objects for
its batch shape (Box2D's BipedalWalker carries state across its own resets, so
reused objects would make a run depend on what ran before), so training
(num_envs) and evaluation (eval_episodes) batch sizes both work;
:meth:`GymBridge.for_evaluation` gives evaluation its own env objects.

``jax.vmap`` (e.g. over seeds): an ordered ``io_callback`` cannot be vmapped,
and JAX refuses any IO callback inside a vmapped ``lax.cond`` ("IO effect not
supported in vmap-of-cond"). ``make(..., callback="pure")`` uses
``jax.pure_callback(vmap_method="broadcast_all")`` instead: one host call steps
all N x B envs of the vmapped batch. That relies on data dependence alone for
ordering (each call consumes the previous call's outputs) and turns off the
stale-state check, because a vmapped ``lax.cond`` runs both branches and
steps the host envs also in the branch it then discards (the loop's idle steps
past ``total_steps``). ``GymBridge.supports_vmap`` says which mode a bridge is in.
"""

from __future__ import annotations

import difflib
import math
import pickle
import threading
import warnings
from typing import Optional

from .quiet_import import brax_envs

brax_envs()  # brax and mujoco.mjx imported quietly, before the imports below

import gymnasium as gym
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import State
from gymnasium import spaces

from .host_call import ordered_host_call

CALLBACKS = ("io", "pure")


def is_gym_id(name: str) -> bool:
    """Whether ``name`` is a registered Gymnasium env id (e.g. ``BipedalWalker-v3``)."""
    return isinstance(name, str) and name in gym.envs.registry


def make(gym_id: str, episode_length: int = 1000, callback: str = "io", **gym_kwargs) -> "GymBridge":
    """Builds a :class:`GymBridge` for the Gymnasium env ``gym_id``.

    Args:
      gym_id: a registered Gymnasium id; its action space must be a ``Box``.
      episode_length: time limit in env steps; reaching it is truncation.
      callback: ``"io"`` (ordered io_callback, the default) or ``"pure"``
        (pure_callback, vmappable; see the module docstring).
      **gym_kwargs: passed to ``gymnasium.make`` (e.g. ``hardcore=True``).

    Raises:
      ValueError (one line): unknown id, a non-Box action or observation
        space, a bad episode_length or callback, or an env that cannot be built.
    """
    return GymBridge(gym_id, episode_length, callback, **gym_kwargs)


def reset_seeds(keys: jax.Array):
    """``(next_keys, seeds)`` for keys (B,): the JAX side of every reset's seed.

    seeds are uint32 (B,); env i is reset with ``seed=int(seeds[i])``.
    """
    pairs = jax.vmap(jax.random.split)(keys)
    seeds = jax.vmap(lambda k: jax.random.bits(k, (), jnp.uint32))(pairs[:, 1])
    return pairs[:, 0], seeds


def episode_seed(seed: int, episode: int) -> int:
    """The seed of an env's ``episode``-th reset (0: its first) after a batch reset gave it ``seed``."""
    if episode == 0:
        return int(seed)
    return int(np.random.SeedSequence([int(seed), int(episode)]).generate_state(1)[0])


def rescale_action(space: spaces.Box, action: np.ndarray) -> np.ndarray:
    """Maps actions in [-1, 1] (clipped) to ``space``'s bounds, in its dtype.

    Works on any leading batch shape; a dimension with an infinite bound gets
    the clipped action itself.
    """
    return _Rescaler(space)(action)


class _Rescaler:
    """:func:`rescale_action` with the bounds' arithmetic done once."""

    def __init__(self, space: spaces.Box):
        low = np.asarray(space.low, np.float64)
        high = np.asarray(space.high, np.float64)
        finite = np.isfinite(low) & np.isfinite(high)
        self.low = np.where(finite, low, -1.0)
        self.half = np.where(finite, 0.5 * (high - low), 1.0)  # unbounded: -1 + (a + 1) = a
        self.dtype = space.dtype

    def __call__(self, action) -> np.ndarray:
        # minimum/maximum rather than np.clip: same result, without np.clip's
        # Python-level dispatch (~10 us per call on these tiny arrays, paid per step).
        a = np.minimum(np.maximum(np.asarray(action, np.float64), -1.0), 1.0)
        return (self.low + (a + 1.0) * self.half).astype(self.dtype)


def _bits(x: jax.Array) -> jax.Array:
    """float32 values as their uint32 bit patterns (packed losslessly into one callback argument)."""
    return jax.lax.bitcast_convert_type(x.astype(jnp.float32), jnp.uint32)


def _one_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return text[0] if text else type(err).__name__


def _time_limits(env):
    """The TimeLimit wrappers around ``env`` (gym.make adds one)."""
    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.wrappers.TimeLimit):
            yield env
        env = env.env


def _elapsed_steps(env) -> list:
    return [w._elapsed_steps for w in _time_limits(env)]


def _set_elapsed_steps(env, counts: list) -> None:
    for w, count in zip(_time_limits(env), counts):
        w._elapsed_steps = count


class _Pool:
    """B Gymnasium envs stepped as one batch, with their step counts."""

    def __init__(self, build, size: int):
        self.envs = [build() for _ in range(size)]
        self.steps = [0] * size  # per env, steps into the current episode
        self.seeds = [0] * size  # per env, the seed its batch reset drew (episode_seed's first argument)
        self.episodes = [0] * size  # per env, episodes started since the batch reset
        self.obs = b""  # bytes of the (size, obs_dim) float32 observations last handed to JAX

    def close(self):
        for env in self.envs:
            env.close()


class GymBridge:
    """A batch of Gymnasium envs behind ``batch_reset`` / ``batch_step`` (see module docstring).

    Attributes:
      gym_id, episode_length, observation_size, action_size: as built.
      action_space, observation_space: the Gymnasium spaces.
      supports_vmap: True for ``callback="pure"``.
    """

    def __init__(self, gym_id: str, episode_length: int = 1000, callback: str = "io", **gym_kwargs):
        if not is_gym_id(gym_id):
            near = difflib.get_close_matches(str(gym_id), list(gym.envs.registry), n=3)
            hint = f"; did you mean {', '.join(near)}?" if near else ""
            raise ValueError(f"unknown Gymnasium env '{gym_id}'{hint}")
        if int(episode_length) <= 0:
            raise ValueError(f"episode_length must be positive, got {episode_length}")
        if callback not in CALLBACKS:
            raise ValueError(f"callback must be one of {', '.join(CALLBACKS)}, got '{callback}'")
        self.gym_id = gym_id
        self.episode_length = int(episode_length)
        self.callback = callback
        self.gym_kwargs = dict(gym_kwargs)
        probe = self._build()
        try:
            act, obs = probe.action_space, probe.observation_space
        finally:
            probe.close()
        if not isinstance(act, spaces.Box):
            raise ValueError(f"Gymnasium env '{gym_id}' has a {type(act).__name__} action space; "
                             "only continuous Box action spaces are supported")
        if not isinstance(obs, spaces.Box):
            raise ValueError(f"Gymnasium env '{gym_id}' has a {type(obs).__name__} observation space; "
                             "only Box observation spaces are supported")
        self.action_space, self.observation_space = act, obs
        self._rescale = _Rescaler(act)
        self.action_size = int(np.prod(act.shape))
        self.observation_size = int(np.prod(obs.shape))
        self._pools: dict[tuple, _Pool] = {}
        self._lock = threading.Lock()

    @property
    def supports_vmap(self) -> bool:
        return self.callback == "pure"

    def __repr__(self):
        return f"GymBridge({self.gym_id!r}, episode_length={self.episode_length}, callback={self.callback!r})"

    def _build(self):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)  # "Humanoid-v4 is out of date"
                return gym.make(self.gym_id, max_episode_steps=self.episode_length, disable_env_checker=True,
                                **self.gym_kwargs)
        except Exception as err:  # noqa: BLE001 - a missing extra, a bad kwarg: one line for the user
            raise ValueError(f"cannot build Gymnasium env '{self.gym_id}': {_one_line(err)}") from None

    def for_evaluation(self) -> "GymBridge":
        """A bridge with the same settings and its own Gymnasium env objects."""
        return GymBridge(self.gym_id, self.episode_length, self.callback, **self.gym_kwargs)

    def close(self) -> None:
        """Closes every pooled Gymnasium env (a later reset builds new ones)."""
        with self._lock:
            for pool in self._pools.values():
                pool.close()
            self._pools.clear()

    # -- the JAX side ----------------------------------------------------------

    def _call(self, fn, result_shapes, *args):
        if self.callback == "io":
            return ordered_host_call(fn, result_shapes, *args)
        return jax.pure_callback(fn, result_shapes, *args, vmap_method="broadcast_all")

    def reset(self, key: jax.Array) -> State:
        """ONE env's first state (no leading axis); for shapes (``jax.eval_shape``)."""
        return jax.tree_util.tree_map(lambda x: x[0], self.batch_reset(key[None]))

    def batch_reset(self, keys: jax.Array) -> State:
        """Resets B = len(keys) envs; each with a seed drawn from its key."""
        batch = keys.shape[0]
        rng, seeds = reset_seeds(keys)
        obs = self._call(self._host_reset, jax.ShapeDtypeStruct((batch, self.observation_size), jnp.float32), seeds)
        zero = jnp.zeros((batch,), jnp.float32)
        zero_int = jnp.zeros((batch,), jnp.int32)
        info = dict(reset_rng=rng, steps=zero_int, next_obs=obs, terminated=zero, truncated=zero,
                    episode_return=zero, last_return=zero, last_length=zero_int)
        return State(pipeline_state=None, obs=obs, reward=zero, done=zero, metrics={}, info=info)

    def batch_step(self, state: State, actions: jax.Array) -> State:
        """Steps the B envs with actions (B, action_size) in [-1, 1]; resets those that end."""
        info = state.info
        batch = actions.shape[0]
        # One packed argument and one packed result: XLA's host-callback cost
        # grows with the number of arrays (about 120 us for one in, one out on a
        # busy 2-core CPU; 300-480 us for the five results unpacked). state.obs,
        # the previous call's output, orders this call after it even for
        # pure_callback, and lets the host check that the state is current.
        packed = jnp.concatenate([_bits(state.obs), _bits(actions), info["steps"].astype(jnp.uint32)[:, None]],
                                 axis=1)
        dim = self.observation_size
        out = self._call(self._host_step, jax.ShapeDtypeStruct((batch, 2 * dim + 3), jnp.float32), packed)
        obs, next_obs = out[:, :dim], out[:, dim:2 * dim]
        reward, terminated, truncated = out[:, 2 * dim], out[:, 2 * dim + 1], out[:, 2 * dim + 2]
        done = jnp.maximum(terminated, truncated)
        is_done = done > 0.5
        steps = info["steps"] + 1
        episode_return = info["episode_return"] + reward
        new_info = dict(
            reset_rng=info["reset_rng"],
            steps=jnp.where(is_done, 0, steps).astype(jnp.int32),
            next_obs=next_obs,
            terminated=terminated,
            truncated=truncated,
            episode_return=jnp.where(is_done, 0.0, episode_return),
            last_return=jnp.where(is_done, episode_return, info["last_return"]),
            last_length=jnp.where(is_done, steps, info["last_length"]).astype(jnp.int32),
        )
        return State(pipeline_state=None, obs=obs, reward=reward, done=done, metrics={}, info=new_info)

    # -- checkpoints of the host envs --------------------------------------------

    def host_state(self, obs) -> Optional[bytes]:
        """The training pool's envs mid-episode, as bytes for a resume checkpoint, or None.

        ``obs`` (B, obs_dim) or (N, B, obs_dim): the loop state's ``env_state.obs``
        saved beside it. Only MuJoCo envs (Gymnasium's ``MujocoEnv``) can be put
        back: their whole ``MjData`` is pickled, derived quantities included
        (Gymnasium reads ``xipos``, ``cfrc_ext``... that the last ``mj_step`` left,
        which the integration state alone does not give back). None where any env
        is not MuJoCo (Box2D), or where the pool is not at ``obs`` (a vmapped
        ``lax.cond`` stepped it in a discarded branch): such a run resumes with
        new episodes.
        """
        obs = np.asarray(obs, np.float32)
        lead = obs.shape[:-1]
        with self._lock:
            pool = self._pools.get(lead)
            if pool is None or pool.obs != obs.tobytes():
                return None
            if not all(isinstance(getattr(env.unwrapped, "data", None), mujoco.MjData) for env in pool.envs):
                return None
            envs = [(env.unwrapped.data, _elapsed_steps(env), env.unwrapped.np_random.bit_generator.state)
                    for env in pool.envs]
            return pickle.dumps({"gym_id": self.gym_id, "lead": lead, "steps": list(pool.steps),
                                 "seeds": list(pool.seeds), "episodes": list(pool.episodes), "obs": pool.obs,
                                 "envs": envs})

    def restore_host_state(self, blob: bytes) -> None:
        """Puts the training pool back as :meth:`host_state` saved it.

        Call after the batch reset that built the pool (the loop's init), with the
        loop state restored from the same checkpoint. Raises ValueError (one line)
        if the bytes are of another env or batch shape.
        """
        saved = pickle.loads(blob)
        lead = tuple(saved["lead"])
        with self._lock:
            pool = self._pools.get(lead)
            if saved["gym_id"] != self.gym_id or pool is None:
                raise ValueError(f"the checkpoint's host envs are {saved['gym_id']} x {lead}, not a pool of "
                                 f"this run's {self.gym_id}")
            for env, (data, elapsed, rng_state) in zip(pool.envs, saved["envs"]):
                mujoco.mj_copyData(env.unwrapped.data, env.unwrapped.model, data)
                _set_elapsed_steps(env, elapsed)
                env.unwrapped.np_random.bit_generator.state = rng_state
            pool.steps, pool.seeds, pool.episodes = list(saved["steps"]), list(saved["seeds"]), list(saved["episodes"])
            pool.obs = saved["obs"]

    # -- the host side (called by XLA) ---------------------------------------------

    def _pool(self, lead: tuple) -> _Pool:
        pool = self._pools.get(lead)
        if pool is None:
            raise RuntimeError(f"gym bridge {self.gym_id}: batch_step on a batch of shape {lead} "
                               "that was never reset")
        return pool

    def _obs(self, obs) -> np.ndarray:
        return np.asarray(obs, np.float32).reshape(self.observation_size)

    def _host_reset(self, seeds):
        seeds = np.asarray(seeds)
        lead = seeds.shape
        with self._lock:
            # Fresh env objects at every batch reset: Box2D keeps state across its own
            # resets (its world is reused), so only new objects make a run a function
            # of its seed alone.
            old = self._pools.pop(lead, None)
            if old is not None:
                old.close()
            pool = self._pools[lead] = _Pool(self._build, math.prod(lead))
            out = np.empty((len(pool.envs), self.observation_size), np.float32)
            pool.seeds = [int(seed) for seed in seeds.reshape(-1)]
            for i, (env, seed) in enumerate(zip(pool.envs, pool.seeds)):
                obs, _ = env.reset(seed=episode_seed(seed, 0))
                out[i] = self._obs(obs)
            pool.obs = out.tobytes()
        return out.reshape(lead + (self.observation_size,))

    def _host_step(self, packed):
        # The per-step cost of the bridge beyond Gymnasium's own step is this
        # function's Python: plain lists and whole-array numpy ops only, no
        # per-element numpy calls (each costs ~1 us, and B envs pay it per step).
        packed = np.asarray(packed)
        lead, dim, act = packed.shape[:-1], self.observation_size, self.action_size
        packed = packed.reshape(-1, packed.shape[-1])
        n = packed.shape[0]
        actions = self._rescale(packed[:, dim:dim + act].view(np.float32)).reshape((n,) + self.action_space.shape)
        steps = packed[:, dim + act].tolist()
        out = np.zeros((n, 2 * dim + 3), np.float32)  # obs, next_obs, reward, terminated, truncated
        next_obs, obs = out[:, dim:2 * dim], out[:, :dim]
        with self._lock:
            pool = self._pool(lead)
            # Bitwise comparison: exact, cheap, and NaN-safe.
            current = pool.steps == steps and pool.obs == packed[:, :dim].tobytes()
            if self.callback == "io" and not current:
                raise RuntimeError(
                    f"gym bridge {self.gym_id}: the JAX env state is not the host envs' current state "
                    "(an old state stepped again, or one restored from a checkpoint); Gymnasium envs "
                    "cannot be rewound")
            limit = self.episode_length
            for i, env in enumerate(pool.envs):
                o, r, term, trunc, _ = env.step(actions[i])
                count = steps[i] + 1
                next_obs[i] = np.reshape(o, dim)
                out[i, 2 * dim] = r
                if term or trunc or count >= limit:
                    if term:
                        out[i, 2 * dim + 1] = 1.0
                    else:
                        out[i, 2 * dim + 2] = 1.0
                    pool.episodes[i] += 1
                    o, _ = env.reset(seed=episode_seed(pool.seeds[i], pool.episodes[i]))
                    count = 0
                obs[i] = np.reshape(o, dim)
                pool.steps[i] = count
            pool.obs = obs.tobytes()
        return out.reshape(lead + (2 * dim + 3,))


__all__ = ["CALLBACKS", "GymBridge", "episode_seed", "is_gym_id", "make", "rescale_action", "reset_seeds"]
