"""Where ``foraging-v0``'s step time goes: a per-part ablation in one process.

Each variant is the benchmark loop of :func:`stigmax.evaluation.bench.measure_one` (random actions,
``step_batch`` with auto-reset, inside one ``lax.scan``) compiled with one part of the step replaced
by a cheap stand-in of the same shape (the result is wrong, only the cost matters). Variants are
timed interleaved (ABAB…) and the medians reported, so a shared machine's noise hits all alike.
The bare kernel of ``../shared/bench/kernel_jax.py`` is timed in the same rounds when it is found.

Run: ``python benchmarks/profile_foraging.py [--agents 32] [--envs 64] [--rounds 5]``.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

import stigmax
from stigmax.core import arena
from stigmax.core import env as core_env
from stigmax.scenarios.foraging import dynamics, observation
from stigmax.scenarios.foraging import env as fenv

KERNEL_DIR = Path(__file__).resolve().parents[2] / "shared" / "bench"


@contextlib.contextmanager
def patched(pairs: list[tuple[Any, str, Any]]) -> Iterator[None]:
    """Temporarily sets ``obj.name = value`` for each triple (only while tracing)."""
    old = [(obj, name, getattr(obj, name)) for obj, name, _ in pairs]
    try:
        for obj, name, value in pairs:
            setattr(obj, name, value)
        yield
    finally:
        for obj, name, value in old:
            setattr(obj, name, value)


def _zeros_like_fn(shape_fn: Callable[..., tuple[int, ...]]) -> Callable[..., Any]:
    return lambda *a, **k: jnp.zeros(shape_fn(*a, **k), jnp.float32)


def _no_reset_step_batch(
    self: Any,
    keys: jax.Array,
    states: Any,
    actions: jax.Array,
    params: Any = None,
    params_batched: bool = False,
) -> Any:
    """``step_batch`` without the auto-reset branch."""
    params = self._params(params)
    axis = 0 if params_batched else None
    split = jax.vmap(jax.random.split)(keys)
    return jax.vmap(self._masked_step, in_axes=(0, 0, 0, axis))(
        split[:, 0], states, actions, params
    )


def ablations() -> dict[str, list[tuple[Any, str, Any]]]:
    """Variant name -> the attribute patches that remove that part."""
    return {
        "full": [],
        "-pheromone update": [(dynamics, "update_pheromone", lambda s, *a: s.pheromone)],
        "-agent collisions": [
            (
                dynamics,
                "resolve_agent_collisions",
                lambda p, *a, **k: (p, jnp.zeros(p.shape[:1], jnp.int32)),
            )
        ],
        "-obstacle/wall push": [
            (
                arena,
                "push_out",
                lambda p, *a: (p, jnp.zeros(p.shape[:1], bool), jnp.zeros(p.shape[:1], bool)),
            )
        ],
        "-items (pickup/carry)": [
            (
                dynamics,
                "move_items",
                lambda s, pos, now_alive, at_nest, p: dynamics.ItemStep(
                    s.items,
                    s.item_status,
                    s.carried,
                    at_nest,
                    at_nest,
                    ~now_alive,
                    ~now_alive,
                    s.food_dist,
                ),
            )
        ],
        "-coverage visit": [(dynamics, "visit", lambda v, *a: v)],
        "-antennae": [
            (observation, "_antennae", _zeros_like_fn(lambda s, *a: (s.pos.shape[0], 4)))
        ],
        "-food sensor": [
            (
                observation,
                "_food_sensor",
                lambda s, p: (jnp.zeros((s.pos.shape[0], 4)), jnp.zeros(s.pos.shape[:1])),
            )
        ],
        "-rays": [
            (observation, "raycast_walls", lambda o, ang, *a: jnp.zeros(ang.shape)),
            (observation, "raycast_obstacles", lambda o, ang, *a: jnp.zeros(ang.shape)),
        ],
        "-neighbour sensor": [
            (observation, "_neighbours", _zeros_like_fn(lambda s, *a: (s.pos.shape[0], 2)))
        ],
        "-nest sensor": [
            (observation, "_nest_sensor", _zeros_like_fn(lambda s, *a: (s.pos.shape[0], 4)))
        ],
        "-whole observation": [
            (
                fenv,
                "observe",
                lambda s, *a: (jnp.zeros((s.pos.shape[0], 23)), jnp.zeros(s.pos.shape[:1])),
            )
        ],
        "-auto-reset": [(core_env.MultiAgentEnv, "step_batch", _no_reset_step_batch)],
    }


def build_loop(env: Any, num_envs: int, chunk: int) -> Callable[..., Any]:
    """The jitted random-action loop of ``measure_one`` (not yet compiled)."""
    n, params, space = env.num_agents, env.default_params, env.action_space()

    def run(key: jax.Array, obs: jax.Array, states: Any) -> tuple[jax.Array, Any, jax.Array]:
        def body(loop: tuple, k: jax.Array) -> tuple[tuple, None]:
            obs, states, total = loop
            k_act, k_env = jax.random.split(k)
            actions = jax.vmap(lambda kk: space.sample(kk, n))(jax.random.split(k_act, num_envs))
            obs, states, reward, *_ = env.step_batch(
                jax.random.split(k_env, num_envs), states, actions, params
            )
            return (obs, states, total + jnp.sum(reward)), None

        (obs, states, total), _ = jax.lax.scan(
            body, (obs, states, jnp.zeros(())), jax.random.split(key, chunk)
        )
        return obs, states, total

    return jax.jit(run)


def kernel_runner(agents: int, envs: int, steps: int) -> Callable[[int], float] | None:
    """A timer of the bare kernel's ``full`` variant, or ``None`` when the file is not there."""
    if not (KERNEL_DIR / "kernel_jax.py").exists():
        return None
    sys.path.insert(0, str(KERNEL_DIR))
    import kernel_jax

    key = jax.random.PRNGKey(0)
    grid = jnp.zeros((envs, kernel_jax.H, kernel_jax.W), jnp.float32)
    pos = jax.random.uniform(key, (envs, agents, 2), minval=0.0, maxval=kernel_jax.W - 1.0)
    compiled = (
        jax.jit(kernel_jax.build(agents, envs, steps, "full")).lower(grid, pos, key).compile()
    )
    jax.block_until_ready(compiled(grid, pos, key))

    def timed(i: int) -> float:
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(grid, pos, jax.random.PRNGKey(i + 1)))
        return agents * envs * steps / (time.perf_counter() - t0)

    return timed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=32)
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--only", nargs="*", default=None, help="variant names to run (default all)")
    ap.add_argument("--arena", type=float, default=None, help="arena_size override")
    a = ap.parse_args()
    overrides = {} if a.arena is None else {"arena_size": a.arena}
    env = stigmax.make("foraging-v0", num_agents=a.agents, **overrides)
    chunk = int(min(2000, max(10, 1_000_000 // (a.agents * a.envs))))
    key = jax.random.key(0)
    obs, states = jax.jit(lambda k: env.reset_batch(jax.random.split(k, a.envs)))(key)
    variants = {k: v for k, v in ablations().items() if a.only is None or k in a.only}
    timers: dict[str, Callable[[int], float]] = {}
    for name, patches in variants.items():
        with patched(patches):
            t0 = time.perf_counter()
            fn = build_loop(env, a.envs, chunk).lower(key, obs, states).compile()
            print(f"compiled {name!r} in {time.perf_counter() - t0:.1f}s", file=sys.stderr)
        jax.block_until_ready(fn(key, obs, states))

        def timed(i: int, fn: Any = fn) -> float:
            t0 = time.perf_counter()
            jax.block_until_ready(fn(jax.random.fold_in(key, i), obs, states))
            return a.agents * a.envs * chunk / (time.perf_counter() - t0)

        timers[name] = timed
    kern = kernel_runner(a.agents, a.envs, chunk) if a.arena is None else None
    if kern is not None:
        timers["bare kernel (full)"] = kern
    rates: dict[str, list[float]] = {k: [] for k in timers}
    for r in range(a.rounds):
        for name, timed in timers.items():
            rates[name].append(timed(r))
    full = statistics.median(rates["full"]) if "full" in rates else None
    print(f"foraging-v0 {a.agents} agents x {a.envs} envs, {chunk} steps/chunk, {a.rounds} rounds")
    print(f"{'variant':<24} {'agent-steps/s':>14} {'step ms':>9} {'share of full step':>19}")
    for name, rs in rates.items():
        m = statistics.median(rs)
        ms = 1e3 * a.agents * a.envs / m
        share = "" if full is None or name.startswith("bare") else f"{1.0 - full / m:>18.0%}"
        print(f"{name:<24} {m:>14,.0f} {ms:>9.3f} {share}")
    if full is not None and kern is not None:
        print(
            f"foraging / bare kernel: {full / statistics.median(rates['bare kernel (full)']):.2f}"
        )


if __name__ == "__main__":
    main()
