"""Where an off-policy training update's time goes (SAC or DDPG on a preset): a per-part ablation.

One process, every part jitted once and timed interleaved (ABAB...), medians of ``--repeats``; parts
are scans of ``--updates`` updates (or as many gradient steps) so dispatch does not count. The parts:

* ``update``: the whole update (step every env, insert, ``updates_per_step`` gradient steps,
  curriculum bookkeeping), learning on;
* ``env``: ``env.step_batch`` alone on random actions; ``collect``: the trainer's env step (actor
  forward + exploration + env step) plus the replay insert;
* ``learn``: the gradient steps of one update, replay sampling included; ``sample``: the sampling
  alone; ``learn_fixed``: the gradient steps on pre-drawn batches, cut into ``target`` (the critic
  target), ``+critic`` (target and the critic's Adam step) and the rest (actor, temperature, Polyak);
* ``matmul floor``: the learn step's matmul FLOPs (XLA ``cost_analysis`` of one step) at the float32
  matmul rate this process measures at the networks' own shapes (``batch x 128 @ 128 x 128``).

Run: ``python benchmarks/profile_offpolicy.py [--preset configs/train/flocking_sac.yaml]``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from stigmax.algos.offpolicy import apply_grads
from stigmax.training import build, load_config


def _filled(tr: Any, ts: Any, key: jax.Array) -> Any:
    """``ts`` with a full buffer of random rows and past ``learning_starts`` (learning on)."""
    data = {}
    for i, (k, v) in enumerate(ts.buffer.data.items()):
        r = jax.random.normal(jax.random.fold_in(key, i), v.shape)
        data[k] = r > 0 if v.dtype == jnp.bool_ else r.astype(v.dtype)
    cap = tr.config.buffer_size
    buffer = ts.buffer.replace(data=data, size=jnp.asarray(cap, jnp.int32))
    return ts.replace(buffer=buffer, env_steps=jnp.asarray(tr.config.learning_starts, jnp.int32))


def _parts(tr: Any, ts: Any, k_updates: int) -> dict[str, tuple[Callable, tuple]]:
    """name -> (jitted fn, args): each runs ``k_updates`` updates' worth of one part."""
    u = tr.updates_per_step
    steps = u * k_updates
    learner = {f: getattr(ts, f) for f in tr.LEARNER_FIELDS}
    keys = jax.random.split(jax.random.PRNGKey(1), steps)
    batches = jax.vmap(lambda k: ts.buffer.sample(k, tr.config.batch_size))(keys)
    e = tr.config.num_envs
    params = tr.stage_params(ts.curriculum.stage)

    def update(ts):
        return tr.run(ts, k_updates)[0]

    def env(runner, key):
        def body(c, k):
            k_a, k_s = jax.random.split(k)
            a = tr.env.action_space().sample(k_a, tr.batch).reshape((e, tr.num_agents, -1))
            out = tr.env.step_batch(jax.random.split(k_s, e), c, a, params)
            return out[1], out[2].sum()

        return jax.lax.scan(body, runner.env_state, jax.random.split(key, k_updates))

    def collect(ts, key):
        def body(s, k):
            runner, rows, _records, _done = tr._env_step(s, k, params)
            return s.replace(runner=runner, buffer=s.buffer.add(rows)), None

        return jax.lax.scan(body, ts, jax.random.split(key, k_updates))[0]

    def learn(learner, buffer, key):
        def body(lr, k):
            return tr._learn(lr, buffer, k)

        return jax.lax.scan(body, learner, jax.random.split(key, k_updates))

    def sample(buffer, keys):
        def body(acc, k):
            b = buffer.sample(k, tr.config.batch_size)
            return acc + sum(jnp.sum(v.astype(jnp.float32)) for v in b.values()), None

        return jax.lax.scan(body, jnp.zeros(()), keys)[0]

    def scan_batches(step):
        def fn(learner, batches, keys):
            return jax.lax.scan(lambda lr, xs: step(lr, *xs), learner, (batches, keys))

        return fn

    def target_only(lr, batch, key):
        return lr, _target(tr, lr, batch, key).sum()

    def target_critic(lr, batch, key):
        lr = dict(lr)
        loss = tr.critic_step(lr, batch, _target(tr, lr, batch, key))[0]
        return lr, loss

    def adam_only(lr, batch, key):
        lr = dict(lr)
        g = jax.tree_util.tree_map(lambda p: p * batch["reward"][0], lr["critic_params"])
        lr["critic_params"], lr["critic_opt"] = apply_grads(
            tr.critic_tx, g, lr["critic_opt"], lr["critic_params"]
        )
        return lr, batch["reward"][0]

    lk = (learner, batches, keys)
    return {
        "update": (jax.jit(update), (ts,)),
        "env": (jax.jit(env), (ts.runner, jax.random.PRNGKey(2))),
        "collect": (jax.jit(collect), (ts, jax.random.PRNGKey(3))),
        "learn": (jax.jit(learn), (learner, ts.buffer, jax.random.PRNGKey(4))),
        "sample": (jax.jit(sample), (ts.buffer, keys)),
        "learn_fixed": (jax.jit(scan_batches(tr.learn_step)), lk),
        "target": (jax.jit(scan_batches(target_only)), lk),
        "target+critic": (jax.jit(scan_batches(target_critic)), lk),
        "critic adam": (jax.jit(scan_batches(adam_only)), lk),
    }


def _target(tr: Any, learner: Any, batch: Any, key: jax.Array) -> jax.Array:
    """The trainer's critic target (SAC samples the next action, DDPG does not)."""
    if tr.NAME == "sac":
        return tr.critic_target(learner, batch, jax.random.split(key)[0])
    return tr.critic_target(learner, batch)


def _matmul_rate(rows: int, width: int, reps: int = 200) -> tuple[Callable, tuple, float]:
    """A jitted chain of ``reps`` ``(rows, width) @ (width, width)`` matmuls and its FLOPs."""
    a = jax.random.normal(jax.random.PRNGKey(0), (rows, width))
    b = jax.random.normal(jax.random.PRNGKey(1), (width, width)) / width

    def f(a, b):
        return jax.lax.fori_loop(0, reps, lambda i, x: x @ b, a)

    return jax.jit(f), (a, b), 2.0 * rows * width * width * reps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="configs/train/flocking_sac.yaml")
    parser.add_argument("--updates", type=int, default=8, help="updates per timed call")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--only", default="", help="comma-separated parts (default: all)")
    args = parser.parse_args()

    setup = build(load_config(args.preset, {}))
    tr = setup.trainer
    ts = _filled(tr, jax.jit(tr.init)(jax.random.PRNGKey(0)), jax.random.PRNGKey(9))
    parts = _parts(tr, ts, args.updates)
    if args.only:
        parts = {k: v for k, v in parts.items() if k in args.only.split(",")}
    mm_fn, mm_args, mm_flops = _matmul_rate(tr.config.batch_size, tr.config.hidden_sizes[0])
    parts["matmul"] = (jax.jit(mm_fn), mm_args)

    compile_s = {}
    for name, (fn, a) in parts.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*a))
        compile_s[name] = time.perf_counter() - t0
    times: dict[str, list[float]] = {k: [] for k in parts}
    for _ in range(args.repeats):  # interleaved: every part once per round
        for name, (fn, a) in parts.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*a))
            times[name].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) / args.updates * 1e3 for k, v in times.items()}  # ms / update

    learner = {f: getattr(ts, f) for f in tr.LEARNER_FIELDS}
    batch = ts.buffer.sample(jax.random.PRNGKey(5), tr.config.batch_size)
    cost = jax.jit(tr.learn_step).lower(learner, batch, jax.random.PRNGKey(6)).compile()
    cost = cost.cost_analysis()
    step_flops = float((cost[0] if isinstance(cost, (list, tuple)) else cost)["flops"])
    mm_gflops = mm_flops / (statistics.median(times["matmul"]) * 1e9)
    u = tr.updates_per_step
    floor_ms = step_flops * u / (mm_gflops * 1e9) * 1e3

    print(
        f"{args.preset}: {tr.NAME}, {tr.num_agents} agents x {tr.config.num_envs} envs, "
        f"{u} gradient steps of {tr.config.batch_size} per update; learn step "
        f"{step_flops / 1e6:.0f} MFLOP; matmul {mm_gflops:.1f} GFLOP/s at "
        f"{tr.config.batch_size}x{tr.config.hidden_sizes[0]}; medians of {args.repeats}, ms/update"
    )
    full = med.get("update", float("nan"))
    rows = [(k, v) for k, v in med.items() if k != "matmul"]
    derived = []
    if {"env", "collect"} <= med.keys():
        derived.append(("  actor fwd + explore + insert", med["collect"] - med["env"]))
    if {"learn", "learn_fixed"} <= med.keys():
        derived.append(("  sampling (learn - learn_fixed)", med["learn"] - med["learn_fixed"]))
    if {"target", "target+critic", "learn_fixed"} <= med.keys():
        derived.append(("  critic step", med["target+critic"] - med["target"]))
        derived.append(("  actor + alpha + polyak", med["learn_fixed"] - med["target+critic"]))
    if {"update", "collect", "learn"} <= med.keys():
        derived.append(
            ("  bookkeeping (update - collect - learn)", full - med["collect"] - med["learn"])
        )
    derived.append(("matmul floor of the gradient steps", floor_ms))
    print(f"{'part':<42} {'ms/update':>10} {'of update':>10} {'compile s':>10}")
    for k, v in rows + derived:
        c = f"{compile_s[k]:10.1f}" if k in compile_s else " " * 10
        share = f"{v / full:10.1%}" if "update" in med else f"{'-':>10}"
        print(f"{k:<42} {v:10.2f} {share} {c}")
    if "update" in med:
        print(f"env steps/s {tr.steps_per_update / full * 1e3:,.0f}")
    if "learn_fixed" in med:
        rate = step_flops * u / (med["learn_fixed"] * 1e6)
        print(f"gradient steps at {rate:.1f} GFLOP/s ({rate / mm_gflops:.0%} of the matmul rate)")


if __name__ == "__main__":
    main()
