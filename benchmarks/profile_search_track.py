"""Where ``search-track-v0``'s step spends its time: per-part ablation, XLA ops and compile time.

Each part of the step runs alone, ``vmap``-ed over the env batch inside a ``lax.scan`` (its output
fed back, so XLA cannot hoist it), next to the whole auto-resetting ``step_batch``; parts are timed
interleaved, medians of ``--repeats``. ``--ops`` adds the compiled step's most expensive XLA ops
from a ``jax.profiler`` trace. The machine is usually shared: read the shares, not the rates.

    python benchmarks/profile_search_track.py --agents 4 --envs 64 --ops
"""

from __future__ import annotations

import argparse
import collections
import glob
import statistics
import tempfile
import time
from collections.abc import Callable
from typing import Any

import jax

from stigmax.scenarios.search_track.dynamics import move_drones, move_targets
from stigmax.scenarios.search_track.env import SearchTrackEnv
from stigmax.scenarios.search_track.observation import observe
from stigmax.scenarios.search_track.reward import eq1_reward, spf_shaping
from stigmax.scenarios.search_track.spf import drone_field


def parts(env: SearchTrackEnv, params: Any) -> dict[str, Callable[[Any, jax.Array], Any]]:
    """``(state, key) -> state`` functions of one env, one per part of the step."""
    c = env.config

    def moves(s: Any, key: jax.Array) -> Any:
        k1, k2 = jax.random.split(key)
        pos, heading = move_drones(
            s.pos, s.heading, jax.random.randint(k1, (c.num_agents,), 0, env.num_moves),
            s.alive, env.num_moves, c.grid_size,
        )  # fmt: skip
        targets = move_targets(k1, k2, s.targets, params.target_move_prob, c.grid_size)
        return s.replace(pos=pos, heading=heading, targets=targets)

    def knowledge(s: Any, key: jax.Array) -> Any:
        know, _ = env._knowledge_step(key, s, s.pos, s.alive, s.targets, s.time + 1, params)
        return s.replace(**know)

    def spf(s: Any, key: jax.Array) -> Any:
        maps = s.maps.at[0, 0, 0, 0].add(s.spf[0, 0, 0] * 1e-30)  # depend on the last output
        return s.replace(spf=drone_field(maps, params, c.spf_kernel_radius, env.use_spf))

    def reward(s: Any, key: jax.Array) -> Any:
        r = eq1_reward(s.stamps, s.time, params.reward_tau)
        shaping = spf_shaping(s.spf, s.pos, s.pos, s.alive)
        return s.replace(reward_sum=s.reward_sum + r[:-1] + shaping)

    def observation(s: Any, key: jax.Array) -> Any:
        return s.replace(spf=observe(s, env.base, env.use_spf)[:, -1] * 0.5)

    def reset(s: Any, key: jax.Array) -> Any:
        return env.reset(key, params)[1]

    return {
        "moves": moves,
        "knowledge (decay, sensing, comms)": knowledge,
        "spf": spf,
        "reward": reward,
        "observation": observation,
        "reset": reset,
    }


def scanned(step: Callable, length: int) -> Callable:
    """``(key, carry) -> carry`` running ``step(carry, key)`` ``length`` times."""

    def run(key: jax.Array, carry: Any) -> Any:
        return jax.lax.scan(lambda c, k: (step(c, k), None), carry, jax.random.split(key, length))[
            0
        ]

    return jax.jit(run)


def op_table(fn: Callable, args: tuple, top: int) -> list[tuple[str, float]]:
    """Shares of the compiled ``fn``'s XLA ops in a ``jax.profiler`` trace of a few calls."""
    jax.block_until_ready(fn(*args))
    with tempfile.TemporaryDirectory() as d:
        jax.profiler.start_trace(d)
        for _ in range(3):
            jax.block_until_ready(fn(*args))
        jax.profiler.stop_trace()
        data = jax.profiler.ProfileData.from_file(
            glob.glob(f"{d}/**/*.xplane.pb", recursive=True)[0]
        )
        spent: collections.Counter = collections.Counter()
        for plane in data.planes:
            for line in plane.lines:
                if line.name.startswith("python"):
                    continue
                for ev in line.events:
                    if "ThunkExecutor" not in ev.name and not ev.name.startswith("end:"):
                        spent[ev.name] += ev.duration_ns
    total = sum(spent.values()) or 1
    return [(name, ns / total) for name, ns in spent.most_common(top)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=20, help="steps per timed scan")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--ops", action="store_true", help="also list the step's top XLA ops")
    args = ap.parse_args()
    env = SearchTrackEnv(num_agents=args.agents)
    params = env.default_params
    e, space = args.envs, env.action_space()
    key = jax.random.key(0)
    _, states = jax.jit(lambda k: env.reset_batch(jax.random.split(k, e), params))(key)

    def full(carry: Any, k: jax.Array) -> Any:
        k_act, k_env = jax.random.split(k)
        actions = jax.vmap(lambda kk: space.sample(kk, args.agents))(jax.random.split(k_act, e))
        return env.step_batch(jax.random.split(k_env, e), carry, actions, params)[1]

    fns = {"step_batch (whole step)": full}
    for name, part in parts(env, params).items():
        fns[name] = lambda carry, k, part=part: jax.vmap(part)(carry, jax.random.split(k, e))
    compiled, compile_s = {}, {}
    for name, fn in fns.items():
        t0, c0 = time.perf_counter(), time.process_time()
        compiled[name] = scanned(fn, args.steps).lower(key, states).compile()
        compile_s[name] = (time.perf_counter() - t0, time.process_time() - c0)
        jax.block_until_ready(compiled[name](key, states))
    times: dict[str, list[float]] = {name: [] for name in fns}
    for i in range(args.repeats):
        for name, fn in compiled.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(jax.random.key(i), states))
            times[name].append((time.perf_counter() - t0) / args.steps)
    med = {name: statistics.median(v) for name, v in times.items()}
    whole = med["step_batch (whole step)"]
    print(f"search-track-v0, {args.agents} drones x {e} envs, 32x32 grid, spf_mode obs_reward")
    print(f"{'part':<36}{'ms/step':>9}{'share':>8}{'compile s (cpu s)':>20}")
    for name, t in med.items():
        wall, cpu = compile_s[name]
        print(f"{name:<36}{t * 1e3:>9.2f}{t / whole:>8.0%}{wall:>12.1f} ({cpu:.1f})")
    print(f"whole step: {e / whole:,.0f} env-steps/s (shared machine: compare shares, not rates)")
    hlo = compiled["step_batch (whole step)"].as_text()
    print(f"compiled step HLO: {hlo.count(chr(10)):,} lines")
    if args.ops:
        print("top XLA ops of the whole step (share of op time):")
        for name, share in op_table(compiled["step_batch (whole step)"], (key, states), 12):
            print(f"  {share:6.1%}  {name}")


if __name__ == "__main__":
    main()
