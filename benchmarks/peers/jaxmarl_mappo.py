"""Child (JaxMARL venv): JaxMARL's own MAPPO-RNN on MPE ``simple_spread``, training speed.

Loads ``baselines/MAPPO/mappo_rnn_mpe.py`` from a JaxMARL checkout (``--repo``; the baselines are
not in the wheel and are never copied into stigmax) with its config
``config/mappo_homogenous_rnn_mpe.yaml`` as shipped (3 agents, 16 envs × 128 steps, GRU 128,
FC 128, 4 epochs × 4 minibatches), except ``TOTAL_TIMESTEPS``, set to ``--updates`` updates. Its
``wandb``, ``hydra`` and ``omegaconf`` imports are stubbed (logging is disabled in that config
anyway; the per-update ``io_callback`` still runs, into a no-op). ``make_train`` is jitted whole,
so: lower + compile timed apart, one warm call, then ``--repeats`` timed calls of ``--updates``
updates each (each call re-initialises the networks, a negligible part). Prints one JSON line.

Usage: ``python jaxmarl_mappo.py --repo /path/to/JaxMARL [--updates 10] [--repeats 2]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import resource
import statistics
import sys
import time
import types
from pathlib import Path


def _stub_modules() -> None:
    """``wandb``, ``hydra`` and ``omegaconf`` as no-op modules (only ``main`` uses them)."""
    wandb = types.ModuleType("wandb")
    wandb.log = lambda *a, **k: None  # type: ignore[attr-defined]
    wandb.init = lambda *a, **k: None  # type: ignore[attr-defined]
    hydra = types.ModuleType("hydra")
    hydra.main = lambda *a, **k: lambda f: f  # type: ignore[attr-defined]
    omegaconf = types.ModuleType("omegaconf")
    omegaconf.OmegaConf = type("OmegaConf", (), {})  # type: ignore[attr-defined]
    for name, module in (("wandb", wandb), ("hydra", hydra), ("omegaconf", omegaconf)):
        sys.modules.setdefault(name, module)


def _number(value: object) -> object:
    """``"2e-3"`` -> 0.002: PyYAML reads exponent floats without a dot as strings (OmegaConf,
    which the baseline's hydra entry point uses, reads them as floats)."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def measure(repo: Path, updates: int, repeats: int) -> dict:
    """Compile time and env-steps/s of ``updates`` updates of JaxMARL's MAPPO-RNN."""
    import jax
    import yaml

    _stub_modules()
    folder = repo / "baselines" / "MAPPO"
    spec = importlib.util.spec_from_file_location(
        "jaxmarl_mappo_rnn_mpe", folder / "mappo_rnn_mpe.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    config = yaml.safe_load((folder / "config" / "mappo_homogenous_rnn_mpe.yaml").read_text())
    config = {k: _number(v) for k, v in config.items()}
    steps_per_update = int(config["NUM_ENVS"]) * int(config["NUM_STEPS"])
    config["TOTAL_TIMESTEPS"] = updates * steps_per_update
    train = module.make_train(config)
    rng = jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    compiled = jax.jit(train).lower(rng).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(rng))
    first_s = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(jax.random.PRNGKey(i + 1)))
        times.append(time.perf_counter() - t0)
    dt = statistics.median(times)
    env_steps = updates * steps_per_update
    num_agents = int(config["NUM_ACTORS"]) // int(config["NUM_ENVS"])
    return {
        "system": "jaxmarl",
        "trainer": "MAPPO-RNN (baselines/MAPPO/mappo_rnn_mpe.py)",
        "scenario": config["ENV_NAME"],
        "jax": jax.__version__,
        "num_agents": num_agents,
        "num_envs": int(config["NUM_ENVS"]),
        "rollout_len": int(config["NUM_STEPS"]),
        "gru_hidden": int(config["GRU_HIDDEN_DIM"]),
        "fc": int(config["FC_DIM_SIZE"]),
        "epochs": int(config["UPDATE_EPOCHS"]),
        "minibatches": int(config["NUM_MINIBATCHES"]),
        "updates_per_call": updates,
        "compile_s": compile_s,
        "first_call_s": first_s,
        "env_steps_per_s": env_steps / dt,
        "agent_steps_per_s": env_steps * num_agents / dt,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "repeats": repeats,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repo", type=Path, required=True, help="a JaxMARL checkout")
    parser.add_argument("--updates", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    print(json.dumps(measure(args.repo, args.updates, args.repeats)))


if __name__ == "__main__":
    main()
