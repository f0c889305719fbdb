"""The paper's Table 3 (critic networks, critic backprops and target-critic calls
per env step) for every algorithm, counted from its update, plus measured time.

    python benchmarks/compute_table.py                                  # halfcheetah, paper sizes
    python benchmarks/compute_table.py --env inverted_pendulum --hidden 32,32 --batch_size 64
    python benchmarks/compute_table.py --env walker2d hopper --no_rates --csv results/cost_per_update.csv  # report --cost

The counts are not typed in: for each algorithm the update is run once and

- critic networks: the members of its critic parameters (the leading axis of an
  ``EnsembleCritic``; 1 for STAC's single critic),
- critic backprops: members whose parameters one update changed (each got a
  gradient step), times the UTD ratio G,
- target-critic calls: members of the lagged critic whose perturbation changes
  the update's TD target, i.e. the ones the target actually evaluates (REDQ: 2 of
  10), times G.

Time: ``ms/update`` is one gradient update (critics, policy, temperature,
Polyak) inside a ``lax.scan`` of updates on a random buffer, the median of
``--repeats`` timed scans; ``env-steps/s`` is
training throughput of the fused loop (act, env step, insert, updates) at
UTD 1, and at the column's G where G > 1. Compile time is excluded.
"""

from __future__ import annotations

import os
import sys

# Run as a script, Python puts benchmarks/ first on sys.path, where benchmarks/envs.py
# would shadow the envs package: look up imports from the repository root instead.
sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from stac_brax import replay_buffer, runner
from stac_brax.config import Config
from stac_brax.loop import init_loop_state, make_chunk
from stac_brax.replay_buffer import Transition
from stac_brax import compile_cache

# The paper's Table 3 columns (plus REDQ, which it ran but did not tabulate): (label, algo, G).
COLUMNS = (("STAC", "stac", 1), ("DROQ G=1", "droq", 1), ("DROQ G=5", "droq", 5), ("SAC", "sac", 1),
           ("TOPSAC", "topsac", 1), ("TQC", "tqc", 1), ("REDQ", "redq", 1))


def num_members(critic_params) -> int:
    """Critic networks in a parameter tree: the ensemble axis of ``EnsembleCritic``, else 1."""
    inner = critic_params["params"]
    if "members" in inner:
        return int(jax.tree_util.tree_leaves(inner["members"])[0].shape[0])
    return 1


def member(tree, i: int, n: int):
    """Member i's slice of an ensemble parameter tree (the whole tree when n == 1)."""
    return tree if n == 1 else jax.tree_util.tree_map(lambda x: x[i], tree)


def perturb_member(tree, i: int, n: int, key):
    """The tree with Gaussian noise added to member i's parameters only."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    keys = jax.random.split(key, len(leaves))
    noisy = []
    for x, k in zip(leaves, keys):
        noise = 0.1 * jax.random.normal(k, x.shape[1:] if n > 1 else x.shape, x.dtype)
        noisy.append(x.at[i].add(noise) if n > 1 else x + noise)
    return jax.tree_util.tree_unflatten(treedef, noisy)


def random_batch(obs_size, action_size, batch_size, key):
    k = jax.random.split(key, 5)
    return Transition(obs=jax.random.normal(k[0], (batch_size, obs_size)),
                      action=jax.random.uniform(k[1], (batch_size, action_size), minval=-1, maxval=1),
                      reward=jax.random.normal(k[2], (batch_size,)),
                      next_obs=jax.random.normal(k[3], (batch_size, obs_size)),
                      terminated=(jax.random.uniform(k[4], (batch_size,)) < 0.05).astype(jnp.float32))


def count_critic_work(agent, obs_size, action_size, batch_size) -> dict:
    """Critic networks, and critic backprops / target-critic calls of ONE update, from running it."""
    state = agent.init(jax.random.key(0))
    batch = random_batch(obs_size, action_size, batch_size, jax.random.key(1))
    n = num_members(state.critic_params)
    new, _ = jax.jit(agent.update)(state, batch, jax.random.key(2), agent.hparams)
    backprops = sum(
        any(not np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(member(state.critic_params, i, n)),
                                                     jax.tree_util.tree_leaves(member(new.critic_params, i, n))))
        for i in range(n))
    k_next, k_drop = jax.random.key(3), jax.random.key(4)
    target = jax.jit(agent.td_target)
    base = np.asarray(target(state, batch, k_next, k_drop, agent.hparams))
    calls = 0
    for i in range(n):
        perturbed = state.replace(target_critic_params=perturb_member(state.target_critic_params, i, n,
                                                                      jax.random.key(10 + i)))
        calls += int(not np.allclose(np.asarray(target(perturbed, batch, k_next, k_drop, agent.hparams)), base))
    return {"networks": n, "backprops": backprops, "target_calls": calls}


def ms_per_update(agent, cfg, obs_size, action_size, updates: int, repeats: int = 1) -> float:
    """Milliseconds of one update in a compiled scan of ``updates`` updates on a random buffer:
    the median over ``repeats`` timed scans (a shared machine's spread is mostly upward)."""
    buf = replay_buffer.init(10_000, obs_size, action_size)
    buf = replay_buffer.insert(buf, random_batch(obs_size, action_size, 10_000, jax.random.key(5)))

    @jax.jit
    def run(state, key):
        def one(state, key):
            k_s, k_u = jax.random.split(key)
            state, metrics = agent.update(state, replay_buffer.sample(buf, k_s, cfg.batch_size), k_u, agent.hparams)
            return state, metrics["critic_loss"]

        return jax.lax.scan(one, state, jax.random.split(key, updates))

    state = agent.init(jax.random.key(0))
    jax.block_until_ready(run(state, jax.random.key(6)))  # compile + warm up
    times = []
    for i in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(run(state, jax.random.key(7 + i)))
        times.append(time.perf_counter() - t)
    return 1000.0 * float(np.median(times)) / updates


def env_steps_per_second(cfg, env, agent) -> float:
    """Transitions/s of the fused training loop, every vector step updating (start_steps 0)."""
    chunk = jax.jit(make_chunk(cfg, env, agent), donate_argnums=0)
    ls = jax.jit(lambda k: init_loop_state(cfg, env, agent, k))(jax.random.key(0))
    ls, _ = chunk(ls)  # compile + warm up
    jax.block_until_ready(ls)
    start = int(ls.env_steps)
    t = time.perf_counter()
    ls, _ = chunk(ls)
    jax.block_until_ready(ls)
    return (int(ls.env_steps) - start) / (time.perf_counter() - t)


def measure(env_name: str, args) -> tuple:
    """(column labels, rows) of Table 3 on ``env_name``: counts, and timings unless --no_timing."""
    wanted = set(args.algos.split(","))
    hidden = tuple(int(w) for w in args.hidden.split(","))
    columns, results, g1_rate = [], [], {}
    for label, algo, utd in COLUMNS:
        if algo not in wanted:
            continue
        base = Config(env=env_name, algo=algo, utd=utd, hidden=hidden, batch_size=args.batch_size,
                      num_envs=args.num_envs, start_steps=0, total_steps=10 ** 7, buffer_size=100_000,
                      chunk_steps=args.chunk_steps)
        setup = runner.prepare(base)
        cfg, env, agent, _ = setup
        counts = count_critic_work(agent, env.observation_size, env.action_size, cfg.batch_size)
        row = {"# critic network": counts["networks"], "# critic backprop": counts["backprops"] * utd,
               "# target critic call": counts["target_calls"] * utd}
        if not args.no_timing:
            row["ms / update"] = ms_per_update(agent, cfg, env.observation_size, env.action_size, args.updates,
                                               args.repeats)
        if not (args.no_timing or args.no_rates):
            if utd == 1 or algo not in g1_rate:  # DROQ G=5 reuses DROQ G=1's UTD-1 figure
                g1 = setup if utd == 1 else runner.prepare(dataclasses.replace(base, utd=1))
                g1_rate[algo] = env_steps_per_second(g1.cfg, g1.env, g1.agent)
            row["env-steps/s (G=1)"] = g1_rate[algo]
            row["env-steps/s (column's G)"] = (row["env-steps/s (G=1)"] if utd == 1
                                               else env_steps_per_second(cfg, env, agent))
        columns.append(label)
        results.append(row)
        print(f"  measured {label} on {env_name}: {row}", flush=True)
    return columns, results


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", nargs="+", default=["halfcheetah"],
                   help="one table per env; each algorithm at that env's preset (its dropout, for STAC)")
    p.add_argument("--hidden", default="256,256")
    p.add_argument("--batch_size", type=int, default=256)
    p.add_argument("--num_envs", type=int, default=16)
    p.add_argument("--updates", type=int, default=200, help="updates timed for ms/update")
    p.add_argument("--repeats", type=int, default=5, help="timed scans of --updates updates; ms/update is their median")
    p.add_argument("--chunk_steps", type=int, default=1000, help="transitions timed for env-steps/s")
    p.add_argument("--algos", default=",".join(a for _, a, _ in COLUMNS), help="subset of columns, by algo name")
    p.add_argument("--no_timing", action="store_true", help="counts only")
    p.add_argument("--no_rates", action="store_true", help="counts and ms/update only (no fused-loop env-steps/s)")
    p.add_argument("--csv", metavar="PATH", help="also write the tables here, one row per env and column "
                   "(the cost file of python -m stac_brax.report --cost)")
    args = p.parse_args()
    compile_cache.enable()  # $STAC_BRAX_COMPILE_CACHE=off times cold compiles
    tables = {env: measure(env, args) for env in args.env}

    if args.csv:
        import csv

        with open(args.csv, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["env", "column", *next(iter(tables.values()))[1][0]])
            writer.writerows([env, label, *row.values()] for env, (columns, results) in tables.items()
                             for label, row in zip(columns, results))
    for env, (columns, results) in tables.items():
        print(f"\nTable 3 per env step, counted from each update ({env}, hidden {args.hidden}, "
              f"batch {args.batch_size}, {args.num_envs} envs, {jax.devices()[0].platform}):\n")
        width = max(len(c) for c in columns) + 2
        print(" " * 26 + "".join(c.rjust(width) for c in columns))
        for name in results[0]:
            cells = [(f"{r[name]:.2f}" if name.startswith("ms") else f"{r[name]:.0f}") if isinstance(r[name], float)
                     else str(r[name]) for r in results]
            print(name.ljust(26) + "".join(c.rjust(width) for c in cells))


if __name__ == "__main__":
    main()
