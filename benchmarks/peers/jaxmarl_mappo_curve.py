"""Child (JaxMARL venv): JaxMARL's own MAPPO-RNN on MPE ``simple_spread``, its return curve.

Loads ``baselines/MAPPO/mappo_rnn_mpe.py`` from a JaxMARL checkout with its config
``config/mappo_homogenous_rnn_mpe.yaml`` as shipped except ``TOTAL_TIMESTEPS`` (``--env-steps``),
stubbing ``wandb``/``hydra``/``omegaconf`` as :mod:`jaxmarl_mappo` does, and vmaps ``--seeds``
seeds one after another through one compiled program (JaxMARL's README vmaps them; that stalled
on XLA:CPU here, with no CPU use). The baseline drops its metrics and logs them through a
per-update ``io_callback`` to wandb, so two source lines are patched at load time
(:data:`PATCHES`, each checked to occur once; the file itself is not copied or changed): ``train``
also returns the rollout infos, and the callback is skipped. Per update and seed the script keeps
the mean return of the episodes that ended in that rollout (``returned_episode_returns`` where
``returned_episode``; JaxMARL's ``MPELogWrapper`` logs each agent's return times the number of
agents, which for this mean is the episode return summed over agents), beside the value JaxMARL
logs (the mean at the rollout's last step).

Writes a JSON file (``--out``): config, per-seed curves, compile and per-seed run wall-clock.

Usage: ``python jaxmarl_mappo_curve.py --repo /path/to/JaxMARL --out curve.json
[--env-steps 1000000] [--seeds 3] [--seed 0]``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import types
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from jaxmarl_mappo import _number, _stub_modules

PATCHES = (
    # Return the per-update metrics (the rollout's info) instead of dropping them.
    (
        'return {"runner_state": runner_state}',
        'return {"runner_state": runner_state, "metric": metric}',
    ),
    # No per-update host callback (its wandb.log is a no-op stub; under vmap it stalled here).
    ("jax.experimental.io_callback(callback, None, metric)", "pass"),
)


def run(repo: Path, env_steps: int, seeds: int, seed: int) -> dict:
    """Trains ``seeds`` vmapped seeds for ``env_steps`` env steps each; the curves and timings."""
    import jax
    import yaml

    _stub_modules()
    folder = repo / "baselines" / "MAPPO"
    source = (folder / "mappo_rnn_mpe.py").read_text()
    for old, new in PATCHES:
        if source.count(old) != 1:
            raise RuntimeError(f"{folder / 'mappo_rnn_mpe.py'}: expected {old!r} exactly once")
        source = source.replace(old, new)
    module = types.ModuleType("jaxmarl_mappo_rnn_mpe")
    module.__file__ = str(folder / "mappo_rnn_mpe.py")
    sys.modules[module.__name__] = module  # its classes look their module up while defined
    exec(compile(source, module.__file__, "exec"), module.__dict__)
    config = yaml.safe_load((folder / "config" / "mappo_homogenous_rnn_mpe.yaml").read_text())
    config = {k: _number(v) for k, v in config.items()}
    config["TOTAL_TIMESTEPS"] = env_steps
    steps_per_update = int(config["NUM_ENVS"]) * int(config["NUM_STEPS"])

    def train_returns(key):
        metric = train_one(key)["metric"]
        ret = metric["returned_episode_returns"]  # (updates, T, actors)
        ended = metric["returned_episode"]
        count = jnp.sum(ended, axis=(1, 2))
        mean_ended = jnp.sum(jnp.where(ended, ret, 0.0), axis=(1, 2)) / jnp.maximum(count, 1)
        return mean_ended, ret[:, -1].mean(axis=-1), count

    import jax.numpy as jnp

    train_one = module.make_train(config)
    train = jax.jit(train_returns)
    keys = jax.random.split(jax.random.PRNGKey(seed), seeds)
    t0 = time.perf_counter()
    compiled = train.lower(keys[0]).compile()
    compile_s = time.perf_counter() - t0
    runs, run_s = [], []
    for k in keys:  # one seed after another (a vmap of the seeds stalled on XLA:CPU here)
        t0 = time.perf_counter()
        runs.append(jax.device_get(jax.block_until_ready(compiled(k))))
        run_s.append(time.perf_counter() - t0)
    mean_ended, logged, count = (np.stack(x) for x in zip(*runs, strict=True))
    num_updates = int(config["NUM_UPDATES"])
    return {
        "system": "jaxmarl",
        "trainer": "MAPPO-RNN (baselines/MAPPO/mappo_rnn_mpe.py)",
        "scenario": config["ENV_NAME"],
        "jax": jax.__version__,
        "machine": platform.processor() or platform.machine(),
        "config": config,
        "seeds": seeds,
        "seed": seed,
        "steps_per_update": steps_per_update,
        "env_steps": [(u + 1) * steps_per_update for u in range(num_updates)],
        "return_mean_ended": np.asarray(mean_ended).tolist(),  # (seeds, updates)
        "return_logged": np.asarray(logged).tolist(),
        "episodes": np.asarray(count).tolist(),
        "return_definition": "episode return summed over agents (MPELogWrapper: per-agent return "
        "x num_agents, averaged over agents), mean over the episodes ended in each rollout",
        "compile_s": compile_s,
        "run_s": run_s,
        "env_steps_per_s": [num_updates * steps_per_update / t for t in run_s],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repo", type=Path, required=True, help="a JaxMARL checkout")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--env-steps", type=int, default=1_000_000, help="per seed")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    result = run(args.repo, args.env_steps, args.seeds, args.seed)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result))
    print(json.dumps({k: result[k] for k in ("compile_s", "run_s", "env_steps_per_s")}))


if __name__ == "__main__":
    main()
