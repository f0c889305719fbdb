"""Env step speed: each env's full step against raw ``mjx.step`` on the same model.

    python benchmarks/env_speed.py                      # the paper's six tasks, 16 envs
    python benchmarks/env_speed.py --envs ant --num_envs 16 128

For each env, after compilation, inside one ``lax.scan`` of ``--steps`` vector steps:
  env       ``jax.vmap(env.step)`` of the env as ``envs.make`` returns it (Brax env
            plus this project's EpisodeWrapper: time limit and auto-reset)
  brax      the bare Brax env's ``step`` (no wrapper)
  raw mjx   ``mjx.step`` on the env's own model, ``n_frames`` times per env step
  ratio     env / raw mjx: the share of physics speed the full step keeps
The healthy check of Brax's ant is also timed in the formulation it ships
(``jnp.where(z < 0.2, 0.0, 1.0)``) next to a comparison cast, since a report
had the first ~50x slower; ``--no-healthy`` skips that part.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

import envs
from envs import PAPER_TASKS


def steps_per_second(step_fn, state, num_envs, action_size, steps, repeats=3):
    """Best of ``repeats`` env-steps/s of ``steps`` scanned vector steps of ``step_fn``."""

    def run(state, key):
        def body(state, k):
            action = jax.random.uniform(k, (num_envs, action_size), minval=-1.0, maxval=1.0)
            return step_fn(state, action), None

        return jax.lax.scan(body, state, jax.random.split(key, steps))[0]

    run = jax.jit(run)
    jax.block_until_ready(run(state, jax.random.key(0)))
    best = 0.0
    for i in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(run(state, jax.random.key(i + 1)))
        best = max(best, num_envs * steps / (time.perf_counter() - t))
    return best


def measure(name, num_envs, steps):
    from mujoco import mjx

    env = envs.make(name)
    bare = env.env  # the Brax env inside the EpisodeWrapper
    keys = jax.random.split(jax.random.key(0), num_envs)
    state = jax.jit(jax.vmap(env.reset))(keys)
    bare_state = jax.jit(jax.vmap(bare.reset))(keys)
    n_frames = int(getattr(bare, "_n_frames", 1))

    def raw_physics(data, action):
        def frame(data, _):
            return mjx.step(bare.sys, data.replace(ctrl=action)), None

        return jax.lax.scan(frame, data, None, length=n_frames)[0]

    data = bare_state.pipeline_state
    wrapped = steps_per_second(jax.vmap(env.step), state, num_envs, env.action_size, steps)
    brax_only = steps_per_second(jax.vmap(bare.step), bare_state, num_envs, env.action_size, steps)
    raw = steps_per_second(jax.vmap(raw_physics), data, num_envs, env.action_size, steps)
    return wrapped, brax_only, raw, n_frames


def healthy_check_formulations(num_envs, steps):
    """env-steps/s of Brax's ant step with its healthy check written two ways."""
    from brax.envs.ant import Ant

    class AntCastHealthy(Ant):
        # Same semantics as Ant.step's jnp.where(...) chain, written as casts.
        def step(self, state, action):
            out = super().step(state, action)
            z = out.pipeline_state.x.pos[0, 2]
            healthy = ((z >= 0.2) & (z <= 1.0)).astype(jnp.float32)
            return out.replace(done=1.0 - healthy)

    results = {}
    for label, cls in (("jnp.where (as shipped)", Ant), ("astype cast", AntCastHealthy)):
        with envs._quiet_construction():
            env = cls(backend="mjx")
        state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), num_envs))
        results[label] = steps_per_second(jax.vmap(env.step), state, num_envs, env.action_size, steps)
    return results


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", nargs="*", default=list(PAPER_TASKS))
    p.add_argument("--num_envs", type=int, nargs="*", default=[16])
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--no-healthy", dest="healthy", action="store_false")
    args = p.parse_args()
    print(f"{'env':26s} {'num_envs':>8s} {'env':>10s} {'brax':>10s} {'raw mjx':>10s} {'ratio':>6s}  (env-steps/s)")
    for name in args.envs:
        for n in args.num_envs:
            wrapped, brax_only, raw, n_frames = measure(name, n, args.steps)
            print(f"{name:26s} {n:8d} {wrapped:10.0f} {brax_only:10.0f} {raw:10.0f} {wrapped / raw:6.2f}"
                  f"  (raw: mjx.step x {n_frames} frames)", flush=True)
    if args.healthy:
        for n in args.num_envs:
            for label, rate in healthy_check_formulations(n, args.steps).items():
                print(f"ant healthy check, {label:24s} num_envs {n}: {rate:8.0f} env-steps/s", flush=True)


if __name__ == "__main__":
    main()
