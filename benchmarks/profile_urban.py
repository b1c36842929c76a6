"""Where ``urban-v0``'s step spends its time: each part of ``step_env`` timed alone, vmapped over
the batch, beside the whole ``step_batch`` (random actions, as ``stigmax bench sim``).

``python benchmarks/profile_urban.py [--agents 20] [--envs 64] [--repeats 5]`` prints one row per
part: microseconds per batch step (median of ``repeats``) and its share of the whole step. Parts
timed alone are not fused with their neighbours, so the shares need not add up to 1; they say
which parts matter. Compile time is excluded.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any

import jax

import stigmax
from stigmax.core import kinematics
from stigmax.core.collisions import resolve_agent_collisions
from stigmax.scenarios.urban import observation, radio, reward, routes, world
from stigmax.scenarios.urban.dynamics import drive, move_traffic, push_robots
from stigmax.scenarios.urban.metrics import contacts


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
    """One function ``(key, state, actions) -> arrays`` per part of the step (one env)."""
    blk, cfg = env.block, env.config

    def motion(k, s, a):
        v, w, power, torque = drive(s, env.command(s, a, params), params)
        pos, heading = kinematics.unicycle_step(s.pos, s.heading, v, w, params.dt)
        return pos, heading, power, torque

    def robot_push(k, s, a):
        return resolve_agent_collisions(
            s.pos, s.alive, params.robot_radius, world_size=(blk.size,) * 2
        )

    def traffic(k, s, a):
        return move_traffic(k, blk, s, params)

    def push_out(k, s, a):
        return push_robots(blk, s, s.pos, s.pos, params)

    def cover(k, s, a):
        return world.cover(blk, s.covered, s.pos, s.alive)

    def progress(k, s, a):
        return routes.waypoint_progress(blk, s, s, params)

    def radio_round(k, s, a):
        return radio.exchange(k, k, blk, s, params)

    def safety(k, s, a):
        gap, kinds = reward.clearance(blk, s, params)
        return gap, contacts(s, s.pos, kinds, params)

    def options(k, s, a):
        return observation.option_features(blk, s)

    def lidar(k, s, a):
        return observation.lidar(k, blk, s, params, cfg.num_rays)

    def hints(k, s, a):
        return observation.coverage_hint(blk, s)

    def observe(k, s, a):
        return observation.observe(k, blk, s, params, cfg.num_rays, cfg.graph_obs)

    def step_env(k, s, a):
        return env.step_env(k, s, a, params)[:3]

    out = {
        "drive + unicycle": motion,
        "robot-robot push": robot_push,
        "traffic (vehicles, pedestrians)": traffic,
        "push out of traffic and buildings": push_out,
        "coverage map": cover,
        "waypoint progress (2 geodesics)": progress,
        "radio (line of sight, delay line)": radio_round,
        "clearance + contacts": safety,
        "observe: option geodesics": options,
        "observe: lidar (3 raycasts)": lidar,
        "observe: coverage hints": hints,
        "observe: all": observe,
        "step_env": step_env,
    }
    return {name: jax.vmap(f) for name, f in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=20)
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    env = stigmax.make("urban-v0", num_agents=args.agents)
    params = env.default_params
    e, n = args.envs, args.agents
    key = jax.random.key(0)
    space = env.action_space()
    _, states = jax.jit(lambda k: env.reset_batch(jax.random.split(k, e), params))(key)
    keys = jax.random.split(key, e)
    actions = jax.vmap(lambda kk: space.sample(kk, n))(keys)
    warm = jax.jit(lambda ks, s, a: env.step_batch(ks, s, a, params)[1])
    for i in range(20):
        states = warm(jax.random.split(jax.random.fold_in(key, i), e), states, actions)

    def full(k, s, a):
        act = jax.vmap(lambda kk: space.sample(kk, n))(jax.random.split(k[0], e))
        return env.step_batch(k, s, act, params)[:3]

    table = {"step_batch + random actions": full, **parts(env, params)}
    whole = None
    print(f"urban-v0, {n} agents x {e} envs, us per batch step (median of {args.repeats})")
    for name, f in table.items():
        t = time_fn(f, keys, states, actions, repeats=args.repeats)
        whole = whole or t
        print(f"{name:<36} {t * 1e6:10.0f} us {t / whole:7.1%}", flush=True)
    print(f"agent-steps/s of the whole step: {e * n / whole:,.0f}")


if __name__ == "__main__":
    main()
