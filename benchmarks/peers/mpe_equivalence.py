"""Steps stigmax's ``mpe-simple-spread-v0`` and JaxMARL's ``MPE_simple_spread_v3`` with the same
actions from the same states and reports the largest differences of observations, rewards and
dones (expected: float32 round-off).

The two run in different venvs and exchange ``.npz`` files. The driver (stigmax's venv) draws
``--episodes`` initial layouts and action sequences with numpy (half of them spawned in a
``--tight`` square so agents collide and the contact force acts), runs our env on them, runs this
same file as a child in the JaxMARL venv (``--peer-python``; ``jaxmarl`` subcommand) on the same
file, and compares. Each episode is stepped ``--steps`` times without auto-reset (past the time
limit: dynamics keep running, dones stay set), for the discrete and the continuous action type.
It also checks that the same reset key gives both envs the same initial state.

Usage: ``python benchmarks/peers/mpe_equivalence.py --peer-python
~/.cache/stigmax-peers/jaxmarl/bin/python [--episodes 200] [--steps 50] [--out results.json]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

MODES = ("discrete", "continuous")


def draw_cases(episodes: int, steps: int, n: int, lms: int, tight: float, seed: int) -> dict:
    """Initial agent/landmark positions and per-step actions of both kinds, from numpy."""
    rng = np.random.default_rng(seed)
    spread = np.where(np.arange(episodes) % 2 == 0, 1.0, tight)[:, None, None]
    return {
        "pos": (rng.uniform(-1, 1, (episodes, n, 2)) * spread).astype(np.float32),
        "landmarks": rng.uniform(-1, 1, (episodes, lms, 2)).astype(np.float32),
        "discrete": rng.integers(0, 5, (episodes, steps, n)).astype(np.int32),
        "continuous": rng.uniform(0, 1, (episodes, steps, n, 5)).astype(np.float32),
        "reset_keys": rng.integers(0, 2**31 - 1, (episodes,)).astype(np.int64),
    }


def run_ours(cases: dict) -> dict:
    """Our env on every case, both action types: obs (E, T, N, F), reward (E, T, N), done."""
    import jax
    import jax.numpy as jnp

    import stigmax
    from stigmax.scenarios.mpe import MPEState

    out: dict[str, np.ndarray] = {}
    _e, n = cases["pos"].shape[:2]
    for mode in MODES:
        env = stigmax.make("mpe-simple-spread-v0", action_type=mode, num_agents=n)
        params = env.default_params

        def episode(pos, landmarks, actions, env=env, params=params):
            state = MPEState(
                time=jnp.zeros((), jnp.int32),
                alive=jnp.ones((n,), bool),
                pos=pos,
                vel=jnp.zeros_like(pos),
                landmarks=landmarks,
                collisions=jnp.zeros((), jnp.int32),
            )

            def step(s, a):
                obs, s, r, term, trunc, _ = env.step_env(jax.random.PRNGKey(0), s, a, params)
                return s, (obs, r, term | trunc)

            return jax.lax.scan(step, state, actions)[1]

        obs, rew, done = jax.jit(jax.vmap(episode))(cases["pos"], cases["landmarks"], cases[mode])
        out[f"{mode}_obs"], out[f"{mode}_reward"] = np.asarray(obs), np.asarray(rew)
        out[f"{mode}_done"] = np.asarray(done)
    env = stigmax.make("mpe-simple-spread-v0", num_agents=n)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(cases["reset_keys"]))
    obs0, state0 = jax.jit(jax.vmap(env.reset))(keys)
    out["reset_obs"] = np.asarray(obs0)
    out["reset_pos"] = np.concatenate([np.asarray(state0.pos), np.asarray(state0.landmarks)], 1)
    return out


def run_jaxmarl(cases: dict) -> dict:
    """JaxMARL's ``MPE_simple_spread_v3`` (``step_env``, no auto-reset) on the same cases."""
    import jax
    import jax.numpy as jnp
    from jaxmarl.environments.mpe.default_params import CONTINUOUS_ACT, DISCRETE_ACT
    from jaxmarl.environments.mpe.simple import State
    from jaxmarl.environments.mpe.simple_spread import SimpleSpreadMPE

    out: dict[str, np.ndarray] = {}
    _e, n = cases["pos"].shape[:2]
    lms = cases["landmarks"].shape[1]
    for mode in MODES:
        kind = DISCRETE_ACT if mode == "discrete" else CONTINUOUS_ACT
        env = SimpleSpreadMPE(num_agents=n, num_landmarks=lms, action_type=kind)

        def episode(pos, landmarks, actions, env=env):
            state = State(
                p_pos=jnp.concatenate([pos, landmarks]),
                p_vel=jnp.zeros((n + lms, 2)),
                c=jnp.zeros((n, env.dim_c)),
                done=jnp.array(False),
                step=jnp.array(0),
            )

            def step(s, a):
                acts = {agent: a[i] for i, agent in enumerate(env.agents)}
                obs, s, rew, dones, _ = env.step_env(jax.random.PRNGKey(0), s, acts)
                return s, (
                    jnp.stack([obs[x] for x in env.agents]),
                    jnp.stack([rew[x] for x in env.agents]),
                    jnp.stack([dones[x] for x in env.agents]),
                )

            return jax.lax.scan(step, state, actions)[1]

        obs, rew, done = jax.jit(jax.vmap(episode))(cases["pos"], cases["landmarks"], cases[mode])
        out[f"{mode}_obs"], out[f"{mode}_reward"] = np.asarray(obs), np.asarray(rew)
        out[f"{mode}_done"] = np.asarray(done)
    env = SimpleSpreadMPE(num_agents=n, num_landmarks=lms)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(cases["reset_keys"]))
    obs0, state0 = jax.jit(jax.vmap(env.reset))(keys)
    out["reset_obs"] = np.stack([np.asarray(obs0[a]) for a in env.agents], axis=1)
    out["reset_pos"] = np.asarray(state0.p_pos)
    return out


def compare(ours: dict, theirs: dict, cases: dict) -> dict:
    """Largest absolute differences per quantity and action type."""
    report: dict[str, object] = {}
    for mode in MODES:
        o, t = ours[f"{mode}_obs"], theirs[f"{mode}_obs"]
        if o.shape != t.shape:
            raise ValueError(
                f"{mode}: observation shapes differ: ours {o.shape}, JaxMARL {t.shape}"
            )
        r_o, r_t = ours[f"{mode}_reward"], theirs[f"{mode}_reward"]
        report[mode] = {
            "obs_max_abs_diff": float(np.abs(o - t).max()),
            "obs_max_abs": float(np.abs(t).max()),
            "reward_max_abs_diff": float(np.abs(r_o - r_t).max()),
            "reward_max_abs": float(np.abs(r_t).max()),
            "done_mismatches": int((ours[f"{mode}_done"] != theirs[f"{mode}_done"]).sum()),
        }
        diff = np.abs(o - t).max(axis=(2, 3))  # (E, T)
        report[mode]["obs_max_abs_diff_by_step"] = diff.max(axis=0).tolist()
        report[mode]["obs_max_abs_diff_wide_spawn"] = float(diff[0::2].max())  # few contacts
        report[mode]["obs_p99_abs_diff"] = float(np.quantile(np.abs(o - t), 0.99))
        # Steps where the agents' rewards differ: some agent was penalised for a collision.
        report[mode]["steps_with_collisions"] = int((r_t.max(-1) - r_t.min(-1) > 0.25).sum())
    report["reset_obs_max_abs_diff"] = float(np.abs(ours["reset_obs"] - theirs["reset_obs"]).max())
    report["reset_pos_max_abs_diff"] = float(np.abs(ours["reset_pos"] - theirs["reset_pos"]).max())
    e, t_steps, n = cases["discrete"].shape
    report["episodes"], report["steps"], report["agents"] = e, t_steps, n
    report["compared_agent_steps"] = e * t_steps * n * len(MODES)
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", nargs="?", default="drive", choices=("drive", "jaxmarl"))
    parser.add_argument("--peer-python", type=Path, help="the JaxMARL venv's python (drive)")
    parser.add_argument("--cases", type=Path, help="jaxmarl: the cases file to read")
    parser.add_argument("--result", type=Path, help="jaxmarl: where to write its trajectories")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--agents", type=int, default=3)
    parser.add_argument("--landmarks", type=int, default=3)
    parser.add_argument("--tight", type=float, default=0.25, help="spawn half-width, odd episodes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="write the report here as JSON")
    args = parser.parse_args()
    if args.mode == "jaxmarl":
        cases = dict(np.load(args.cases))
        np.savez(args.result, **run_jaxmarl(cases))
        return
    if args.peer_python is None:
        parser.error("--peer-python is required (the JaxMARL venv, benchmarks/peers/install.py)")
    cases = draw_cases(
        args.episodes, args.steps, args.agents, args.landmarks, args.tight, args.seed
    )
    with tempfile.TemporaryDirectory() as tmp:
        case_file, peer_file = Path(tmp) / "cases.npz", Path(tmp) / "jaxmarl.npz"
        np.savez(case_file, **cases)
        t0 = time.perf_counter()
        subprocess.run(
            [
                str(args.peer_python.expanduser()),
                __file__,
                "jaxmarl",
                "--cases",
                str(case_file),
                "--result",
                str(peer_file),
            ],
            check=True,
        )
        theirs = dict(np.load(peer_file))
    ours = run_ours(cases)
    report = compare(ours, theirs, cases)
    report["wall_s"] = time.perf_counter() - t0
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    worst = max(report[m]["obs_max_abs_diff"] for m in MODES)  # type: ignore[index]
    mismatched = sum(report[m]["done_mismatches"] for m in MODES)  # type: ignore[index]
    sys.exit(0 if worst < 1e-3 and mismatched == 0 else 1)


if __name__ == "__main__":
    main()
