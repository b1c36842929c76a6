"""Validates stigmax's recurrent MAPPO against JaxMARL's own MAPPO-RNN on MPE ``simple_spread``.

Both train at JaxMARL's published MAPPO-RNN settings (``configs/train/mpe_simple_spread_mappo.yaml``
maps each one; JaxMARL's own file is used as shipped) for the same number of env steps and seeds,
one seed after another through one compiled program per side, in the same conditions. The return
is the same on both sides: the episode return summed over agents, averaged over the episodes that
ended in each update's rollout (ours: ``episode/return``; JaxMARL's: ``returned_episode_returns``
of its ``MPELogWrapper``, which multiplies each agent's return by the number of agents).

Steps (each writes a JSON under ``--results``, default ``docs/results/mpe_validation/``)::

    python benchmarks/validate_mappo_mpe.py ours [--seeds 3] [--env-steps 250000]
    python benchmarks/validate_mappo_mpe.py jaxmarl --peer-python PY --jaxmarl-repo DIR [...]
    python benchmarks/validate_mappo_mpe.py report    # figure (PNG) and summary.json

``ours`` runs in this venv; ``jaxmarl`` runs ``benchmarks/peers/jaxmarl_mappo_curve.py`` in the
JaxMARL venv (``benchmarks/peers/install.py``). ``report`` takes each seed's final return as the
mean over its last ``--tail`` share of updates and passes when our mean over seeds is at least the
lowest JaxMARL seed's (ours ends at least as good, within JaxMARL's seed spread).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "train" / "mpe_simple_spread_mappo.yaml"
RESULTS = REPO / "docs" / "results" / "mpe_validation"


def machine() -> str:
    """The CPU model and core count, for the result files."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                import os

                return f"{line.split(':', 1)[1].strip()}, {os.cpu_count()} cores"
    except OSError:
        pass
    return platform.processor() or platform.machine()


def time_limit_as_terminal(env: object) -> object:
    """``env`` with its time limit reported as ``terminated`` instead of ``truncated``: how
    JaxMARL's MAPPO treats it (``done`` ends the return, no bootstrap). A diagnostic variant."""
    from stigmax.core.env import Wrapper

    class TimeLimitTerminal(Wrapper):
        def step_env(self, key, state, actions, params):
            obs, state, reward, terminated, truncated, info = self.env.step_env(
                key, state, actions, params
            )
            return obs, state, reward, terminated | truncated, truncated & False, info

    return TimeLimitTerminal(env)  # type: ignore[arg-type]


def run_ours(
    config_path: Path,
    env_steps: int,
    seeds: int,
    seed: int,
    out: Path,
    overrides: dict | None = None,
    terminal: bool = False,
) -> dict:
    """Our MAPPO from the config file, ``seeds`` seeds one after another; curves and timings,
    written to ``out`` after every seed (a cut-off run keeps the seeds it finished)."""
    import jax
    import yaml

    import stigmax
    from stigmax.algos.mappo import make_train
    from stigmax.algos.mappo_config import make_config

    raw = yaml.safe_load(config_path.read_text())
    algo = {**raw["algo"], "total_env_steps": env_steps, **(overrides or {})}
    env = stigmax.make(raw["env"], **raw.get("env_config", {}))
    if terminal:
        env = time_limit_as_terminal(env)
    cfg = make_config(algo)
    train = make_train(cfg, env)
    trainer = train.trainer  # type: ignore[attr-defined]

    def curve(key: jax.Array) -> tuple[jax.Array, jax.Array]:
        _, metrics = train(key)
        return metrics["episode/return"], metrics["episodes"]

    keys = jax.random.split(jax.random.PRNGKey(seed), seeds)
    jitted = jax.jit(curve)
    t0 = time.perf_counter()
    compiled = jitted.lower(keys[0]).compile()
    compile_s = time.perf_counter() - t0
    returns: list[list[float]] = []
    episodes: list[list[float]] = []
    run_s: list[float] = []
    result: dict = {}
    for k in keys:
        t0 = time.perf_counter()
        r, e = jax.device_get(jax.block_until_ready(compiled(k)))
        run_s.append(time.perf_counter() - t0)
        returns.append(np.asarray(r).tolist())
        episodes.append(np.asarray(e).tolist())
        result = _ours_result(raw, cfg, trainer, jax.__version__, seed, returns, episodes, run_s)
        result["compile_s"] = compile_s
        result["config_file"] = str(config_path.relative_to(REPO))
        result["variant"] = {"algo_overrides": overrides or {}, "time_limit_as_terminal": terminal}
        out.write_text(json.dumps(result) + "\n")
    return result


def _ours_result(
    raw: dict,
    cfg: object,
    trainer: object,
    jax_version: str,
    seed: int,
    returns: list,
    episodes: list,
    run_s: list,
) -> dict:
    """The ``ours.json`` record of the seeds finished so far."""
    steps = trainer.steps_per_update  # type: ignore[attr-defined]
    num_updates = trainer.num_updates  # type: ignore[attr-defined]
    return {
        "system": "stigmax",
        "trainer": "recurrent MAPPO (stigmax.algos.mappo)",
        "scenario": raw["env"],
        "jax": jax_version,
        "machine": machine(),
        "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},  # type: ignore[attr-defined]
        "seeds": len(returns),
        "seed": seed,
        "steps_per_update": steps,
        "env_steps": [(u + 1) * steps for u in range(num_updates)],
        "return_mean_ended": returns,
        "episodes": episodes,
        "return_definition": "episode return summed over agents, mean over the episodes ended in "
        "each rollout (episode/return)",
        "run_s": run_s,
        "env_steps_per_s": [num_updates * steps / t for t in run_s],
    }


def final_returns(curves: np.ndarray, tail: float) -> np.ndarray:
    """Each seed's mean return over its last ``tail`` share of updates (NaN updates skipped)."""
    k = max(1, round(curves.shape[1] * tail))
    return np.nanmean(curves[:, -k:], axis=1)


def scripted_returns(env_id: str, episodes: int = 512) -> dict[str, float]:
    """Mean episode return (summed over agents) of the ``random`` and ``mpe_assigned`` policies
    over ``episodes`` fresh episodes each: reference levels for the figure."""
    import jax
    import jax.numpy as jnp

    import stigmax
    from stigmax.core.policy import make_policy

    env = stigmax.make(env_id)
    steps = int(env.default_params.max_steps)
    out = {}
    for name in ("random", "mpe_assigned"):
        policy = make_policy(name, env)

        def episode(key: jax.Array, policy=policy) -> jax.Array:
            k_reset, k_run = jax.random.split(key)
            obs, state = env.reset(k_reset)

            def step(carry: tuple, k: jax.Array) -> tuple[tuple, jax.Array]:
                obs, state = carry
                k_act, k_env = jax.random.split(k)
                act, _ = policy.act(k_act, obs, policy.init_carry(env.num_agents))
                obs, state, r, *_ = env.step_env(k_env, state, act, env.default_params)
                return (obs, state), jnp.sum(r)

            return jnp.sum(jax.lax.scan(step, (obs, state), jax.random.split(k_run, steps))[1])

        keys = jax.random.split(jax.random.PRNGKey(123), episodes)
        out[name] = float(jnp.mean(jax.jit(jax.vmap(episode))(keys)))
    return out


def report(results: Path, tail: float) -> dict:
    """Summary numbers and the figure from ``jaxmarl.json``, ``ours.json`` and any variant of ours
    (``ours_<label>.json``, e.g. ``--time-limit-terminal``), each against JaxMARL's seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ["jaxmarl", "ours", *sorted(p.stem for p in results.glob("ours_*.json"))]
    runs = {name: json.loads((results / f"{name}.json").read_text()) for name in names}
    summary: dict[str, object] = {"tail_share": tail, "machine": runs["ours"]["machine"]}
    fig, ax = plt.subplots(figsize=(7.0, 4.2))
    palette = iter(["tab:green", "tab:purple", "tab:red", "tab:brown"])
    colours = {"ours": "tab:blue", "jaxmarl": "tab:orange"}
    labels = {"ours": "stigmax MAPPO, JaxMARL's settings", "jaxmarl": "JaxMARL MAPPO-RNN"}
    for name in names[2:]:
        colours[name] = next(palette)
        labels[name] = "stigmax, " + name.removeprefix("ours_").replace("_", " ")
    for name, run in runs.items():
        curves = np.asarray(run["return_mean_ended"], np.float64)
        x = np.asarray(run["env_steps"], np.float64)
        finals = final_returns(curves, tail)
        summary[name] = {
            "env_steps_per_seed": int(x[-1]),
            "seeds": int(curves.shape[0]),
            "final_return_per_seed": finals.tolist(),
            "final_return_mean": float(finals.mean()),
            "final_return_std": float(finals.std(ddof=1)) if len(finals) > 1 else 0.0,
            "first_update_return_mean": float(np.nanmean(curves[:, 0])),
            "compile_s": run["compile_s"],
            "run_s_per_seed": run["run_s"],
            "env_steps_per_s_per_seed": run["env_steps_per_s"],
            "variant": run.get("variant", {}),
        }
        for c in curves:
            ax.plot(x, c, color=colours[name], alpha=0.25, lw=0.8)
        ax.plot(x, np.nanmean(curves, axis=0), color=colours[name], lw=2.0, label=labels[name])
    levels = scripted_returns(runs["ours"]["scenario"])
    summary["scripted_returns"] = levels
    for name, style in (("random", ":"), ("mpe_assigned", "--")):
        ax.axhline(levels[name], color="grey", ls=style, lw=1.0, label=f"{name} policy")
    theirs = summary["jaxmarl"]
    for name in names[1:]:
        ours = summary[name]
        ours["pass"] = bool(  # type: ignore[index]
            ours["final_return_mean"] >= min(theirs["final_return_per_seed"])  # type: ignore[index]
        )
        ours["speed_ratio_over_jaxmarl"] = float(  # type: ignore[index]
            np.mean(ours["env_steps_per_s_per_seed"])  # type: ignore[index]
            / np.mean(theirs["env_steps_per_s_per_seed"])  # type: ignore[index]
        )
    ax.set_xlabel("env steps (per seed)")
    ax.set_ylabel("episode return, summed over agents")
    ax.set_title("MPE simple_spread, 3 agents, MAPPO-RNN (thin lines: seeds)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(results / "return_curves.png", dpi=120)
    (results / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("step", choices=("ours", "jaxmarl", "report"))
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--config", type=Path, default=CONFIG)
    parser.add_argument("--env-steps", type=int, default=250_000, help="per seed")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--peer-python", type=Path, help="jaxmarl: the JaxMARL venv's python")
    parser.add_argument("--jaxmarl-repo", type=Path, help="jaxmarl: a JaxMARL checkout")
    parser.add_argument("--tail", type=float, default=0.1, help="report: share of final updates")
    parser.add_argument("--label", default="ours", help="ours: result file <label>.json")
    parser.add_argument(
        "--set", action="append", default=[], help="ours: algo override key=value (a variant)"
    )
    parser.add_argument(
        "--time-limit-terminal",
        action="store_true",
        help="ours: treat the time limit as terminal, as JaxMARL's MAPPO does (a variant)",
    )
    args = parser.parse_args()
    args.results.mkdir(parents=True, exist_ok=True)
    if args.step == "ours":
        import yaml

        out = args.results / f"{args.label}.json"
        sets = {k: yaml.safe_load(v) for k, v in (x.split("=", 1) for x in args.set)}
        result = run_ours(
            args.config.resolve(),
            args.env_steps,
            args.seeds,
            args.seed,
            out,
            sets,
            args.time_limit_terminal,
        )
        print(json.dumps({k: result[k] for k in ("compile_s", "run_s", "env_steps_per_s")}))
    elif args.step == "jaxmarl":
        if args.peer_python is None or args.jaxmarl_repo is None:
            parser.error("jaxmarl needs --peer-python and --jaxmarl-repo")
        script = REPO / "benchmarks" / "peers" / "jaxmarl_mappo_curve.py"
        cmd = [str(args.peer_python.expanduser()), str(script), "--repo", str(args.jaxmarl_repo)]
        cmd += ["--out", str(args.results / "jaxmarl.json"), "--env-steps", str(args.env_steps)]
        cmd += ["--seeds", str(args.seeds), "--seed", str(args.seed)]
        sys.exit(subprocess.run(cmd, check=False).returncode)
    else:
        print(json.dumps(report(args.results, args.tail), indent=2))


if __name__ == "__main__":
    main()
