"""The paper's six Gymnasium MuJoCo-v4 tasks, written directly on MJX.

Each task loads the XML asset shipped inside the installed ``gymnasium`` package
(``gymnasium/envs/mujoco/assets``; nothing is copied into this repository), keeps
Gymnasium v4's frame skip, observation, reward terms, healthy/termination rule
and reset noise, and is one pure ``reset(rng) -> State`` / ``step(state, action)
-> State`` pair for ONE env in MuJoCo Playground's style (batch it with
``jax.vmap``; ``envs.make`` adds the time limit and auto-reset).

Conventions shared by every task:

* Actions arrive in [-1, 1]^nu and are rescaled to the model's ``ctrlrange``
  (``ctrl = center + half_range * action``). All six v4 XMLs have symmetric
  ranges (humanoid +-0.4, the rest +-1), so this is ``ctrl = high * action``; the
  control cost is computed on ``ctrl``, i.e. on the action Gymnasium would have
  received. Actions are not clipped (Gymnasium does not clip either; MuJoCo
  clamps ``ctrl`` to ``ctrlrange`` itself).
* ``done`` is termination only (1.0 when the v4 healthy rule fails); the 1000-step
  time limit is truncation and belongs to ``envs.wrappers.EpisodeWrapper``.
  With ``terminate_when_unhealthy=True`` (v4's default, the only mode here) the
  healthy reward is paid on every step, the terminal one included, as in v4.
* Healthy checks are written as casts (``(a & b).astype(float32)``), never as
  ``jnp.where`` chains (see docs/performance.md and benchmarks/envs.py).
* ``metrics`` holds every named reward term and every key of v4's ``info`` dict.
* Physics options (solver, iterations, line-search iterations, integrator) are
  per task, chosen from measured speed and parity error (docs/envs.md); pass
  ``solver=``, ``iterations=``, ``ls_iterations=``, ``integrator=`` to override.
  ``None`` keeps the XML's value, except that MJX has no PGS solver, so
  humanoid.xml's PGS becomes Newton.
* Quantities Gymnasium reads from ``mjData`` after ``mj_step`` (``xpos``,
  ``xipos``, ``site_xpos``, ``cinert``, ``cvel``, ``qfrc_actuator``,
  ``qfrc_constraint``) are read from MJX's data after ``mjx.step`` in the same
  way, i.e. from the kinematics of the last substep's start, exactly as v4 does;
  ``cfrc_ext`` is filled by ``mjx.rne_postconstraint`` where a task observes it,
  as v4's ``mj_rnePostConstraint`` does.
"""

from __future__ import annotations

import importlib.resources
from typing import ClassVar

from .quiet_import import brax_envs

brax_envs()  # brax and mujoco.mjx imported quietly, before the imports below

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from brax.io import mjcf
from mujoco import mjx

_SOLVERS = {"cg": mujoco.mjtSolver.mjSOL_CG, "newton": mujoco.mjtSolver.mjSOL_NEWTON}
_CONES = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}
_INTEGRATORS = {
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "rk4": mujoco.mjtIntegrator.mjINT_RK4,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
}


def asset_path(xml_file: str) -> str:
    """Path of ``xml_file`` inside the installed gymnasium package's MuJoCo assets."""
    return str(importlib.resources.files("gymnasium") / "envs" / "mujoco" / "assets" / xml_file)


def load_model(xml_file: str, solver=None, iterations=None, ls_iterations=None, integrator=None,
               cone=None) -> mujoco.MjModel:
    """Loads a gymnasium asset and applies the physics options (``None`` keeps the XML's value;
    the XML's PGS solver, which MJX lacks, becomes Newton). ``cone``: "pyramidal" (every v4
    XML's) or "elliptic" (not v4; used by the ant parity test, docs/envs.md "Known divergence")."""
    model = mujoco.MjModel.from_xml_path(asset_path(xml_file))
    if solver is not None:
        model.opt.solver = _SOLVERS[solver.lower()]
    elif model.opt.solver == mujoco.mjtSolver.mjSOL_PGS:
        model.opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    if iterations is not None:
        model.opt.iterations = int(iterations)
    if ls_iterations is not None:
        model.opt.ls_iterations = int(ls_iterations)
    if integrator is not None:
        model.opt.integrator = _INTEGRATORS[integrator.lower()]
    if cone is not None:
        model.opt.cone = _CONES[cone.lower()]
    return model


def _impl(data):
    """MJX keeps some mjData fields (cinert, cfrc_ext) on ``data._impl``."""
    return getattr(data, "_impl", data)


class GymV4Env(Env):
    """Shared MJX base of the v4 tasks: model loading, action scaling, frame skip.

    Subclasses set ``xml_file``, ``frame_skip``, ``options`` (their default
    physics options), ``metric_names`` and implement ``_reset_qpos_qvel``,
    ``_obs`` and ``_reward_done``.
    """

    xml_file: ClassVar[str]
    frame_skip: ClassVar[int]
    options: ClassVar[dict] = {}
    metric_names: ClassVar[tuple[str, ...]]
    needs_cfrc_ext: ClassVar[bool] = False

    def __init__(self, **options):
        unknown = set(options) - {"solver", "iterations", "ls_iterations", "integrator", "cone"}
        if unknown:
            raise TypeError(f"{type(self).__name__}: unknown option(s) {sorted(unknown)}")
        self.physics_options = {**self.options, **options}
        self.mj_model = load_model(self.xml_file, **self.physics_options)
        # Brax's System is an mjx.Model that also carries ``mj_model`` (used by
        # the renderer in stac_brax/evaluate.py); mjx.step accepts it as is.
        self.sys = mjcf.load_model(self.mj_model)
        lo, hi = self.mj_model.actuator_ctrlrange.T
        self._ctrl_center = jnp.asarray((hi + lo) / 2, jnp.float32)
        self._ctrl_half = jnp.asarray((hi - lo) / 2, jnp.float32)
        self._init_qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        self._init_qvel = jnp.zeros(self.mj_model.nv, jnp.float32)
        self._data0 = mjx.make_data(self.mj_model)
        self.dt = float(self.mj_model.opt.timestep) * self.frame_skip

    # -- Brax Env interface --------------------------------------------------
    @property
    def observation_size(self) -> int:
        return int(jax.eval_shape(self.reset, jax.random.key(0)).obs.shape[-1])

    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    @property
    def backend(self) -> str:
        return "mjx"

    def reset(self, rng: jax.Array) -> State:
        data = self.forward(*self._reset_qpos_qvel(rng))
        zero = jnp.zeros((), jnp.float32)
        metrics = {name: zero for name in self.metric_names}
        return State(pipeline_state=data, obs=self._obs(data), reward=zero, done=zero, metrics=metrics, info={})

    def step(self, state: State, action: jax.Array) -> State:
        before = state.pipeline_state
        ctrl = self._ctrl_center + self._ctrl_half * action
        data = self.physics_step(before, ctrl)
        reward, done, metrics = self._reward_done(before, data, ctrl)
        return state.replace(pipeline_state=data, obs=self._obs(data), reward=reward, done=done, metrics=metrics)

    def forward(self, qpos, qvel):
        """MJX data at ``qpos``, ``qvel`` after ``mjx.forward``, like v4's ``set_state``.

        ``mjx.forward`` writes normalised free-joint quaternions back into ``qpos``;
        MuJoCo C's ``mj_forward`` leaves ``qpos`` alone (v4's reset observation holds
        the noisy, unnormalised quaternion), so the given ``qpos`` is put back.
        """
        data = mjx.forward(self.sys, self._data0.replace(qpos=qpos, qvel=qvel))
        return data.replace(qpos=qpos)

    def physics_step(self, data, ctrl):
        """``frame_skip`` ``mjx.step``s at fixed ``ctrl`` (plus rne_postconstraint where observed)."""
        data = data.replace(ctrl=ctrl)
        data = jax.lax.fori_loop(0, self.frame_skip, lambda _, d: mjx.step(self.sys, d), data)
        if self.needs_cfrc_ext:
            data = mjx.rne_postconstraint(self.sys, data)
        return data

    # -- task parts --------------------------------------------------------------
    def _uniform(self, rng, scale, n):
        return jax.random.uniform(rng, (n,), jnp.float32, -scale, scale)

    def _normal(self, rng, scale, n):
        return scale * jax.random.normal(rng, (n,), jnp.float32)

    def _reset_qpos_qvel(self, rng):
        raise NotImplementedError

    def _obs(self, data):
        raise NotImplementedError

    def _reward_done(self, before, data, ctrl):
        raise NotImplementedError


def _f32(x):
    return x.astype(jnp.float32)


class _Planar(GymV4Env):
    """Hopper and Walker2d: forward velocity + healthy reward - ctrl cost, uniform reset noise."""

    forward_reward_weight = 1.0
    ctrl_cost_weight = 1e-3
    healthy_reward = 1.0
    reset_noise_scale = 5e-3
    metric_names = ("reward_forward", "reward_ctrl", "reward_healthy", "x_position", "x_velocity")

    def _reset_qpos_qvel(self, rng):
        k1, k2 = jax.random.split(rng)
        nq, nv = self.mj_model.nq, self.mj_model.nv
        return (self._init_qpos + self._uniform(k1, self.reset_noise_scale, nq),
                self._init_qvel + self._uniform(k2, self.reset_noise_scale, nv))

    def _obs(self, data):
        return jnp.concatenate([data.qpos[1:], jnp.clip(data.qvel, -10.0, 10.0)])

    def _healthy(self, data):
        raise NotImplementedError

    def _reward_done(self, before, data, ctrl):
        x_velocity = (data.qpos[0] - before.qpos[0]) / self.dt
        forward = self.forward_reward_weight * x_velocity
        ctrl_cost = self.ctrl_cost_weight * jnp.sum(jnp.square(ctrl))
        healthy_reward = jnp.asarray(self.healthy_reward, jnp.float32)
        reward = forward + healthy_reward - ctrl_cost
        done = 1.0 - self._healthy(data)
        metrics = dict(reward_forward=forward, reward_ctrl=-ctrl_cost, reward_healthy=healthy_reward,
                       x_position=data.qpos[0], x_velocity=x_velocity)
        return reward, done, metrics


class Hopper(_Planar):
    """Hopper-v4: obs 11 (qpos[1:], clip(qvel, +-10)), act 3, frame skip 4 (dt 0.008)."""

    xml_file = "hopper.xml"
    frame_skip = 4
    options = dict(solver="newton", iterations=4, ls_iterations=4)

    def _healthy(self, data):
        z, angle = data.qpos[1], data.qpos[2]
        state = jnp.concatenate([data.qpos, data.qvel])[2:]
        ok = jnp.all((state > -100.0) & (state < 100.0)) & (z > 0.7) & (angle > -0.2) & (angle < 0.2)
        return _f32(ok)


class Walker2d(_Planar):
    """Walker2d-v4: obs 17 (qpos[1:], clip(qvel, +-10)), act 6, frame skip 4 (dt 0.008)."""

    xml_file = "walker2d.xml"
    frame_skip = 4
    options = dict(solver="newton", iterations=4, ls_iterations=4)

    def _healthy(self, data):
        z, angle = data.qpos[1], data.qpos[2]
        return _f32((z > 0.8) & (z < 2.0) & (angle > -1.0) & (angle < 1.0))


class HalfCheetah(GymV4Env):
    """HalfCheetah-v4: obs 17 (qpos[1:], qvel), act 6, frame skip 5 (dt 0.05); never terminates."""

    xml_file = "half_cheetah.xml"
    frame_skip = 5
    options = dict(solver="newton", iterations=4, ls_iterations=4)
    forward_reward_weight = 1.0
    ctrl_cost_weight = 0.1
    reset_noise_scale = 0.1
    metric_names = ("reward_run", "reward_ctrl", "x_position", "x_velocity")

    def _reset_qpos_qvel(self, rng):
        k1, k2 = jax.random.split(rng)
        nq, nv = self.mj_model.nq, self.mj_model.nv
        return (self._init_qpos + self._uniform(k1, self.reset_noise_scale, nq),
                self._init_qvel + self._normal(k2, self.reset_noise_scale, nv))

    def _obs(self, data):
        return jnp.concatenate([data.qpos[1:], data.qvel])

    def _reward_done(self, before, data, ctrl):
        x_velocity = (data.qpos[0] - before.qpos[0]) / self.dt
        forward = self.forward_reward_weight * x_velocity
        ctrl_cost = self.ctrl_cost_weight * jnp.sum(jnp.square(ctrl))
        metrics = dict(reward_run=forward, reward_ctrl=-ctrl_cost, x_position=data.qpos[0], x_velocity=x_velocity)
        return forward - ctrl_cost, jnp.zeros((), jnp.float32), metrics


class InvertedDoublePendulum(GymV4Env):
    """InvertedDoublePendulum-v4: obs 11 (x, sin/cos of both angles, clip(qvel), clip(qfrc_constraint)),
    act 1, frame skip 5 (dt 0.05); terminates when the tip's height y <= 1."""

    xml_file = "inverted_double_pendulum.xml"
    frame_skip = 5
    options = dict(solver="newton", iterations=4, ls_iterations=4)
    metric_names = ("reward_alive", "reward_dist", "reward_vel")

    def _reset_qpos_qvel(self, rng):
        k1, k2 = jax.random.split(rng)
        nq, nv = self.mj_model.nq, self.mj_model.nv
        return self._init_qpos + self._uniform(k1, 0.1, nq), self._init_qvel + self._normal(k2, 0.1, nv)

    def _obs(self, data):
        return jnp.concatenate([
            data.qpos[:1], jnp.sin(data.qpos[1:]), jnp.cos(data.qpos[1:]),
            jnp.clip(data.qvel, -10.0, 10.0), jnp.clip(data.qfrc_constraint, -10.0, 10.0),
        ])

    def _reward_done(self, before, data, ctrl):
        x, _, y = data.site_xpos[0]
        dist_penalty = 0.01 * x**2 + (y - 2.0) ** 2
        v1, v2 = data.qvel[1], data.qvel[2]
        vel_penalty = 1e-3 * v1**2 + 5e-3 * v2**2
        alive = jnp.asarray(10.0, jnp.float32)
        metrics = dict(reward_alive=alive, reward_dist=-dist_penalty, reward_vel=-vel_penalty)
        return alive - dist_penalty - vel_penalty, _f32(y <= 1.0), metrics


class Ant(GymV4Env):
    """Ant-v4 (``use_contact_forces=False``, v4's default): obs 27 (qpos[2:], qvel), act 8,
    frame skip 5 (dt 0.05); healthy while the state is finite and 0.2 <= torso z <= 1.0.
    ``use_contact_forces=True`` appends the 84 clipped ``cfrc_ext`` and the contact cost."""

    xml_file = "ant.xml"
    frame_skip = 5
    options = dict(solver="newton", iterations=10, ls_iterations=10)
    ctrl_cost_weight = 0.5
    contact_cost_weight = 5e-4
    healthy_reward = 1.0
    reset_noise_scale = 0.1
    metric_names = ("reward_forward", "reward_ctrl", "reward_survive", "reward_contact", "x_position",
                    "y_position", "distance_from_origin", "x_velocity", "y_velocity", "forward_reward")

    def __init__(self, use_contact_forces: bool = False, **options):
        self.use_contact_forces = bool(use_contact_forces)
        self.needs_cfrc_ext = self.use_contact_forces
        super().__init__(**options)
        self._torso = self.mj_model.body("torso").id

    def _reset_qpos_qvel(self, rng):
        k1, k2 = jax.random.split(rng)
        nq, nv = self.mj_model.nq, self.mj_model.nv
        return (self._init_qpos + self._uniform(k1, self.reset_noise_scale, nq),
                self._init_qvel + self._normal(k2, self.reset_noise_scale, nv))

    def _contact_forces(self, data):
        return jnp.clip(_impl(data).cfrc_ext, -1.0, 1.0)

    def _obs(self, data):
        parts = [data.qpos[2:], data.qvel]
        if self.use_contact_forces:
            parts.append(self._contact_forces(data).ravel())
        return jnp.concatenate(parts)

    def _reward_done(self, before, data, ctrl):
        xy_before, xy_after = before.xpos[self._torso, :2], data.xpos[self._torso, :2]
        x_velocity, y_velocity = (xy_after - xy_before) / self.dt
        ctrl_cost = self.ctrl_cost_weight * jnp.sum(jnp.square(ctrl))
        contact_cost = jnp.zeros((), jnp.float32)
        if self.use_contact_forces:
            contact_cost = self.contact_cost_weight * jnp.sum(jnp.square(self._contact_forces(data)))
        healthy_reward = jnp.asarray(self.healthy_reward, jnp.float32)
        reward = x_velocity + healthy_reward - ctrl_cost - contact_cost
        state = jnp.concatenate([data.qpos, data.qvel])
        z = data.qpos[2]
        healthy = _f32(jnp.all(jnp.isfinite(state)) & (z >= 0.2) & (z <= 1.0))
        metrics = dict(reward_forward=x_velocity, reward_ctrl=-ctrl_cost, reward_survive=healthy_reward,
                       reward_contact=-contact_cost, x_position=xy_after[0], y_position=xy_after[1],
                       distance_from_origin=jnp.linalg.norm(xy_after), x_velocity=x_velocity,
                       y_velocity=y_velocity, forward_reward=x_velocity)
        return reward, 1.0 - healthy, metrics


class Humanoid(GymV4Env):
    """Humanoid-v4: obs 376 (qpos[2:], qvel, cinert, cvel, qfrc_actuator, cfrc_ext), act 17,
    frame skip 5 (dt 0.015); healthy while 1.0 < qpos z < 2.0."""

    xml_file = "humanoid.xml"
    frame_skip = 5
    options = dict(solver="newton", iterations=10, ls_iterations=10)
    needs_cfrc_ext = True
    forward_reward_weight = 1.25
    ctrl_cost_weight = 0.1
    healthy_reward = 5.0
    reset_noise_scale = 1e-2
    metric_names = ("reward_linvel", "reward_quadctrl", "reward_alive", "x_position", "y_position",
                    "distance_from_origin", "x_velocity", "y_velocity", "forward_reward")

    def __init__(self, **options):
        super().__init__(**options)
        mass = np.asarray(self.mj_model.body_mass, np.float32)
        self._mass_weights = jnp.asarray(mass / mass.sum())

    def _reset_qpos_qvel(self, rng):
        k1, k2 = jax.random.split(rng)
        nq, nv = self.mj_model.nq, self.mj_model.nv
        return (self._init_qpos + self._uniform(k1, self.reset_noise_scale, nq),
                self._init_qvel + self._uniform(k2, self.reset_noise_scale, nv))

    def _obs(self, data):
        impl = _impl(data)
        return jnp.concatenate([data.qpos[2:], data.qvel, impl.cinert.ravel(), data.cvel.ravel(),
                                data.qfrc_actuator, impl.cfrc_ext.ravel()])

    def _mass_center(self, data):
        return (self._mass_weights @ data.xipos)[:2]

    def _reward_done(self, before, data, ctrl):
        xy_after = self._mass_center(data)
        x_velocity, y_velocity = (xy_after - self._mass_center(before)) / self.dt
        forward = self.forward_reward_weight * x_velocity
        ctrl_cost = self.ctrl_cost_weight * jnp.sum(jnp.square(ctrl))
        healthy_reward = jnp.asarray(self.healthy_reward, jnp.float32)
        z = data.qpos[2]
        healthy = _f32((z > 1.0) & (z < 2.0))
        metrics = dict(reward_linvel=forward, reward_quadctrl=-ctrl_cost, reward_alive=healthy_reward,
                       x_position=xy_after[0], y_position=xy_after[1],
                       distance_from_origin=jnp.linalg.norm(xy_after), x_velocity=x_velocity,
                       y_velocity=y_velocity, forward_reward=forward)
        return forward + healthy_reward - ctrl_cost, 1.0 - healthy, metrics


TASKS = {
    "ant": Ant,
    "halfcheetah": HalfCheetah,
    "hopper": Hopper,
    "humanoid": Humanoid,
    "inverted_double_pendulum": InvertedDoublePendulum,
    "walker2d": Walker2d,
}

# Faster variants, NOT v4-equivalent: semi-implicit Euler instead of RK4 and one Newton
# iteration (docs/envs.md has their speed and parity error). name -> (class, option overrides).
FAST_OPTIONS = dict(integrator="euler", solver="newton", iterations=1, ls_iterations=4)
VARIANTS: dict[str, tuple[type, dict]] = {
    f"{name}_fast": (TASKS[name], FAST_OPTIONS) for name in ("ant", "hopper", "humanoid", "walker2d")
}
