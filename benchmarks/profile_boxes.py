"""Where ``boxes-v0``'s step spends its time: each part of ``step_env`` timed alone, vmapped over
the batch, beside the whole ``step_batch`` (random actions, as ``stigmax bench sim``).

``python benchmarks/profile_boxes.py [--agents 8] [--envs 1024] [--repeats 5]`` prints one row
per part: microseconds per batch step (median of ``repeats``) and its share of the whole step.
Parts timed alone are not fused with their neighbours, so the shares add up to more or less than
1; they say which parts matter. Compile time is excluded.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

import stigmax
from stigmax.core import kinematics
from stigmax.scenarios.boxes import dynamics, mechanics, observation, reward
from stigmax.scenarios.boxes.types import FREE


def time_fn(fn: Callable[..., Any], *args: Any, repeats: int, min_s: float = 0.2) -> float:
    """Median seconds per call of the jitted ``fn`` (after one warm-up call)."""
    f = jax.jit(fn)
    jax.block_until_ready(f(*args))
    rates = []
    for _ in range(repeats):
        calls, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < min_s:
            jax.block_until_ready(f(*args))
            calls += 1
        rates.append((time.perf_counter() - t0) / calls)
    return statistics.median(rates)


def parts(env: Any, params: Any) -> dict[str, Callable[..., Any]]:
    """One function ``(keys (E,), states, actions (E, N, 2)) -> arrays`` per part of the step."""
    c = env.config
    b, size = c.max_boxes, c.arena_size

    def per_env(f: Callable[..., Any]) -> Callable[..., Any]:
        return jax.vmap(f)

    def wander(k, s, a):
        radius = mechanics.box_radius(s.box_big, params)
        return dynamics.wander_boxes(
            k, s.box_pos, s.box_heading, s.box_status == FREE, radius, params, size
        )

    def drive(k, s, a):
        count = mechanics.grippers(s.grip, b)
        v, w, waiting = dynamics.wheel_command(a, s.grip, s.box_big, count, params)
        pos, heading = kinematics.unicycle_step(s.pos, s.heading, v, w, params.dt)
        return pos, heading, waiting

    def push(k, s, a):
        radius = mechanics.box_radius(s.box_big, params)
        waiting = s.grip >= 0
        return dynamics.push_apart(
            s.pos, s.pos, waiting, s.grip, s.box_pos, s.box_status, radius, params, size
        )

    def carry_drop_deliver(k, s, a):
        box_pos, _ = mechanics.carry_layout(s.grip, s.pos, s.heading, s.box_pos, s.box_big, params)
        out = mechanics.drop_pairs(s.grip, s.box_status, s.pos, params, keep=False)
        deliver = mechanics.delivered_boxes(out[0], out[1], s.box_big, s.pos, params)
        return box_pos, out, deliver

    def spots(k, s, a):
        radius = mechanics.box_radius(s.box_big, params)
        return mechanics.random_spots(k, b, jnp.max(radius) + 0.12, params, size)

    def grip(k, s, a):
        return mechanics.grip_boxes(s, params)

    def light_args(s):
        radius = mechanics.box_radius(s.box_big, params)
        count = mechanics.grippers(s.grip, b)
        emit = mechanics.emitting(s.box_status, s.box_big, count).astype(jnp.float32)
        intensity = jnp.where(s.box_big, params.big_intensity, params.small_intensity)
        return (s.pos, s.heading, s.box_pos, emit, intensity, radius, params)

    def light(k, s, a):
        return observation.light_readings(*light_args(s))

    def light_direct(k, s, a):
        return observation.light_readings_reference(*light_args(s))

    def prox(k, s, a):
        return observation.proximity(s, mechanics.box_radius(s.box_big, params), params, size)

    def observe(k, s, a):
        return observation.observe(s, params, size)

    def rew(k, s, a):
        nest = reward.nest_terms(s.pos, s.heading, mechanics.nest_of(params))
        has, gap = mechanics.pair_gaps(s.grip, s.pos, params)
        return reward.step_reward(
            c.task, s, s.prev_light, nest, (has, gap), s.grip >= 0, s.grip >= 0, params
        )

    def noise(k, s, a):
        return observation.noisy(k, s.last_obs, params)

    def keys(k, s, a):
        return jax.random.split(k, 4)

    def step_env(k, s, a):
        return env.step_env(k, s, a, params)[:3]

    out = {
        "keys (split 4)": keys,
        "wander_boxes": wander,
        "wheels + unicycle": drive,
        "push_apart (robots, boxes, walls)": push,
        "carry + drop + deliver": carry_drop_deliver,
        "random_spots (16 candidates/box)": spots,
        "grip_boxes": grip,
        "observe: light (direct formula)": light_direct,
        "observe: light": light,
        "observe: proximity raycasts": prox,
        "observe: all 31 features": observe,
        "reward": rew,
        "noisy (std 0)": noise,
        "step_env": step_env,
    }
    return {name: per_env(f) for name, f in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=8)
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--only", default="", help="comma-separated part names to time")
    args = parser.parse_args()
    env = stigmax.make("boxes-v0", num_agents=args.agents)
    params = env.default_params
    e, n = args.envs, args.agents
    key = jax.random.key(0)
    space = env.action_space()
    _, states = jax.jit(lambda k: env.reset_batch(jax.random.split(k, e), params))(key)
    keys = jax.random.split(key, e)
    actions = jax.vmap(lambda kk: space.sample(kk, n))(keys)
    # A state some way into an episode: robots have moved, some boxes are gripped.
    warm = jax.jit(lambda ks, s, a: env.step_batch(ks, s, a, params)[1])
    for i in range(50):
        states = warm(jax.random.split(jax.random.fold_in(key, i), e), states, actions)

    def full(k, s, a):
        act = jax.vmap(lambda kk: space.sample(kk, n))(jax.random.split(k[0], e))
        return env.step_batch(k, s, act, params)[:3]

    table = {"step_batch + random actions": full, **parts(env, params)}
    only = [x for x in args.only.split(",") if x]
    whole = None
    print(f"boxes-v0, {n} agents x {e} envs, us per batch step (median of {args.repeats})")
    for name, f in table.items():
        if only and name not in only and whole is not None:
            continue
        t = time_fn(f, keys, states, actions, repeats=args.repeats)
        whole = whole or t
        print(f"{name:<36} {t * 1e6:10.0f} us {t / whole:7.1%}", flush=True)
    print(f"agent-steps/s of the whole step: {e * n / whole:,.0f}")


if __name__ == "__main__":
    main()
