"""Where an on-policy training update's time goes: simulator vs rollout vs PPO update, per preset.

For each preset (``configs/train/<name>.yaml``), in this one process, jitted and timed after warm-up
(median of ``--repeats``, variants interleaved so a shared machine's noise hits all alike):

* ``sim``: the env alone, ``rollout_len`` steps of random actions in every env (the simulator's own
  speed at the trainer's agents x envs, the targets' denominator);
* ``rollout``: the trainer's rollout (env step + actor and critic forward + bookkeeping);
* ``learn``: the PPO epochs x minibatches on one fixed rollout (GRU BPTT, losses, Adam);
* ``update``: one whole update (rollout + learn + curriculum), as ``trainer.run`` does it.

It also reports one minibatch gradient step's FLOPs (XLA ``cost_analysis``), the learn part's
achieved FLOP/s and this machine's f32 matmul peak (a 1024^3 ``dot``), so the update can be judged
against the arithmetic floor. Run: ``python benchmarks/profile_train.py [--presets foraging ...]``.
It runs on the code on ``PYTHONPATH`` too (an old checkout), for A/B comparisons.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

ROOT = Path(__file__).resolve().parents[1]
PRESETS = ("foraging", "flocking_ppo", "urban_coarse_gcn", "search_track_ippo")


def _time(fn: Callable[[], Any], repeats: int) -> float:
    """Median wall seconds of ``fn()`` (blocked until ready) over ``repeats`` calls."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def matmul_peak(size: int = 1024, repeats: int = 5) -> float:
    """This machine's f32 matmul rate, FLOP/s, on a ``size``-cubed ``dot``."""
    a = jnp.ones((size, size), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    jax.block_until_ready(f(a))
    return 2 * size**3 / _time(lambda: f(a), repeats)


def _flops(fn: Callable[..., Any], *args: Any) -> float:
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    if isinstance(cost, list):  # older JAX: one dict per computation
        cost = cost[0]
    return float(cost.get("flops", float("nan"))) if cost else float("nan")


def profile(name: str, repeats: int, overrides: dict[str, Any]) -> dict[str, float]:
    """The per-part seconds of one update of preset ``name`` (see the module docstring)."""
    from stigmax.training import build, load_config

    setup = build(load_config(str(ROOT / f"configs/train/{name}.yaml"), overrides))
    tr = setup.trainer
    cfg, env = tr.config, tr.env
    e, n, t = cfg.num_envs, tr.num_agents, cfg.rollout_len
    ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
    params = tr.stage_params(jnp.zeros((), jnp.int32))
    space = env.action_space()

    @jax.jit
    def sim(key: jax.Array, states: Any) -> Any:
        def body(s: Any, k: jax.Array) -> tuple[Any, jax.Array]:
            k_act, k_env = jax.random.split(k)
            acts = jax.vmap(lambda kk: space.sample(kk, n))(jax.random.split(k_act, e))
            _obs, s, reward, *_ = env.step_batch(jax.random.split(k_env, e), s, acts, params)
            return s, jnp.sum(reward)

        return jax.lax.scan(body, states, jax.random.split(key, t))

    rollout = jax.jit(lambda s, k: tr._rollout(s, k, params))
    run = jax.jit(tr.run, static_argnums=1)
    key = jax.random.PRNGKey(1)
    ts, _ = run(ts, 2)  # a few updates in, so the networks are not at their init
    _runner, traj, last_value, _eps = rollout(ts, key)

    # The learn part on a fixed rollout: a whole update minus its rollout, by substituting the
    # rollout's outputs (the trainer's own `_learn` when it has one, so this runs on old code too).
    learn = None
    if hasattr(tr, "_learn"):
        learn = jax.jit(lambda s: tr._learn(s, traj, last_value, jax.random.PRNGKey(2)))

    states = ts.runner.env_state
    parts: dict[str, Callable[[], Any]] = {
        "sim": lambda: sim(key, states),
        "rollout": lambda: rollout(ts, key),
        "update": lambda: run(ts, 1),
    }
    if learn is not None:
        parts["learn"] = lambda: learn(ts)
    for f in parts.values():  # compile and warm up
        jax.block_until_ready(f())
    times: dict[str, list[float]] = {k: [] for k in parts}
    for _ in range(repeats):  # interleaved
        for k, f in parts.items():
            times[k].append(_time(f, 1))
    out = {k: statistics.median(v) for k, v in times.items()}
    out.setdefault("learn", out["update"] - out["rollout"])
    out["env_steps"] = float(e * t)
    out["agents"] = float(n)
    out["learn_flops"] = _minibatch_flops(tr, ts, traj) * cfg.epochs * cfg.num_minibatches
    return out


def _minibatch_flops(tr: Any, ts: Any, traj: Any) -> float:
    """XLA's FLOP count of one minibatch's loss and gradient (no optimiser), on the rollout's shapes."""
    from stigmax.algos.ppo_core import chunk_sequences, chunk_start_carries

    cfg = tr.config
    data = {
        "obs": traj.obs,
        "critic_in": traj.critic_in,
        "action": traj.action,
        "log_prob": traj.log_prob,
        "value": traj.value,
        "alive": traj.alive,
        "reset": traj.reset,
        "advantages": traj.reward,
        "returns": traj.reward,
    }
    chunks = chunk_sequences(data, cfg.chunk_len)
    chunks["actor_h0"] = chunk_start_carries(traj.actor_h, cfg.chunk_len)
    chunks["critic_h0"] = chunk_start_carries(traj.critic_h, cfg.chunk_len)
    size = chunks["actor_h0"].shape[0] // cfg.num_minibatches
    batch = {k: v[:size] if k.endswith("_h0") else v[:, :size] for k, v in chunks.items()}
    grad = jax.value_and_grad(tr._loss, argnums=(0, 1), has_aux=True)
    return _flops(grad, ts.actor_params, ts.critic_params, batch, ts.value_stats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=list(PRESETS))
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    peak = matmul_peak()
    print(
        f"f32 matmul peak (1024^3 dot): {peak / 1e9:.1f} GFLOP/s  [{jax.devices()[0]}]", flush=True
    )
    head = f"{'preset':<18}{'sim ms':>9}{'rollout':>9}{'learn':>9}{'update':>9}"
    print(head + f"{'train/sim':>10}{'env-st/s':>10}{'learn GF/s':>11}")
    for name in args.presets:
        r = profile(name, args.repeats, {})
        rate = r["env_steps"] / r["update"]
        gf = r.get("learn_flops", float("nan")) / r["learn"] / 1e9
        print(
            f"{name:<18}{1e3 * r['sim']:>9.1f}{1e3 * r['rollout']:>9.1f}{1e3 * r['learn']:>9.1f}"
            f"{1e3 * r['update']:>9.1f}{r['sim'] / r['update']:>10.3f}{rate:>10,.0f}{gf:>11.1f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
