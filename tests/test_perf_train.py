"""The training speed paths against the straightforward ones: reused compiled chunks in
``stigmax.training.train`` and the rollout/learn split of MAPPO's update."""

from __future__ import annotations

import jax
import numpy as np
import pytest

TIMING = {"seconds", "agent_steps_per_s", "env_steps_per_s"}


def _config() -> dict:
    return {
        "env": "cuetest-v0",
        "env_config": {"num_agents": 2, "max_steps": 4},
        "algo": {
            "num_envs": 4,
            "rollout_len": 10,
            "chunk_len": 5,
            "epochs": 2,
            "hidden": 8,
            "layer_norm": False,
            "total_env_steps": 4 * 10 * 4,
        },
        "run": {"log_every": 2, "eval_every": 2, "eval_episodes": 2, "checkpoint_every": 2},
    }


def _records(run_dir) -> list[dict]:
    from stigmax.training.runlog import MetricsLog

    return [
        {k: v for k, v in r.items() if k not in TIMING}
        for r in MetricsLog.read(run_dir / "metrics.jsonl")
    ]


def test_train_twice_reuses_the_compiled_chunk_and_gives_the_same_run(cue_env, tmp_path):
    """A second ``train`` of the same config reuses the first one's jitted chunk (no new trace)
    and trains exactly the same run; resuming it reuses the same setup."""
    from stigmax.training import load_run, loop, train

    a = train(_config(), {"run.progress": False}, out=tmp_path / "a", max_updates=2)
    entry = loop._compiled_setup(
        loop.apply_overrides({**loop.default_config(), **_config()}, {"run.progress": False})
    )
    run = entry.runners[0]
    traces = run._cache_size()
    b = train(_config(), {"run.progress": False}, out=tmp_path / "b", max_updates=2)
    assert entry.runners[0] is run and run._cache_size() == traces
    _, sa = load_run(a)
    _, sb = load_run(b)
    for x, y in zip(jax.tree_util.tree_leaves(sa), jax.tree_util.tree_leaves(sb), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert _records(a) == _records(b)
    # Resuming rebuilds nothing either: its written config.yaml maps to the same setup (the restored
    # state's arrays may still trace the chunk once more).
    train(None, resume=b)  # the two remaining updates
    assert entry.runners[0] is run
    assert [r["update"] for r in _records(b)] == [2, 4]


def test_a_re_registered_env_is_built_afresh(cue_env, monkeypatch):
    """The reuse is keyed on the registry entry too: the same id registered again builds again."""
    import dataclasses

    from stigmax.core import registry
    from stigmax.training import loop

    raw = {**loop.default_config(), **_config()}
    first = loop._compiled_setup(raw)
    assert loop._compiled_setup(raw) is first
    again = dataclasses.replace(registry._REGISTRY[cue_env])  # an equal but new entry
    monkeypatch.setitem(registry._REGISTRY, cue_env, again)
    assert loop._compiled_setup(raw) is not first


@pytest.mark.parametrize("critic", ["centralized", "local"])
def test_update_is_rollout_then_learn(cue_env, critic):
    """``update`` is ``_rollout`` followed by ``_learn`` with the keys it splits off (up to
    round-off: the parts compile as separate programs here)."""
    from stigmax.algos.mappo import MAPPO, make_config
    from stigmax.core.registry import make

    env = make(cue_env, num_agents=2, max_steps=4)
    tr = MAPPO(env, make_config({**_config()["algo"], "critic": critic}))
    ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
    new, metrics = jax.jit(tr.update)(ts)

    def parts(ts):
        _, k_roll, k_train, _ = jax.random.split(ts.key, 4)
        _, traj, last_value, _ = tr._rollout(ts, k_roll, tr.stage_params(ts.curriculum.stage))
        return tr._learn(ts, traj, last_value, k_train)

    (actor, critic_params, *_), learned = jax.jit(parts)(ts)
    for got, want in ((actor, new.actor_params), (critic_params, new.critic_params)):
        for x, y in zip(
            jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want), strict=True
        ):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-8)
    assert set(learned) < set(metrics)
    for k, v in learned.items():
        np.testing.assert_allclose(np.asarray(v), np.asarray(metrics[k]), rtol=1e-5, err_msg=k)
