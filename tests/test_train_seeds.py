"""Seeds as a batch (``stigmax.training.seeds``): seed k of a vmapped batch is the single-seed run of
seed k; per-seed run directories, logs with the diagnostics, checkpoints; seed parsing; collapse flag."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from stigmax.training import load_run, train
from stigmax.training.seeds import collapsed, parse_seeds, train_seeds


def _tiny(env_id: str) -> dict:
    return {
        "env": env_id,
        "env_config": {"num_agents": 2, "max_steps": 4},
        "algo": {
            "num_envs": 4,
            "rollout_len": 10,
            "chunk_len": 5,
            "epochs": 2,
            "hidden": 16,
            "layer_norm": False,
            "total_env_steps": 4 * 10 * 4,
            "shard": False,
        },
        "run": {
            "log_every": 2,
            "eval_every": 2,
            "eval_episodes": 2,
            "checkpoint_every": 2,
            "progress": False,
        },
    }


def _records(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_seed_k_of_a_batch_equals_the_single_seed_run(cue_env, tmp_path):
    config = _tiny(cue_env)
    dirs = train_seeds(config, "3,5", out=tmp_path / "batch")
    assert [d.name for d in dirs] == ["seed_3", "seed_5"]
    single = train(config, {"run.seed": 5}, out=tmp_path / "single")
    batch_recs, single_recs = _records(dirs[1]), _records(single)
    assert len(batch_recs) == len(single_recs) == 2
    for b, s in zip(batch_recs, single_recs, strict=True):
        assert b["seed"] == 5 and b["update"] == s["update"]
        for key in (
            "policy_loss",
            "value_loss",
            "entropy",
            "explained_variance",
            "grad_norm_actor",
            "eval/hits",
            "episode/return",
        ):
            np.testing.assert_allclose(b[key], s[key], rtol=2e-4, atol=1e-5, err_msg=key)
    # Both runners flag a collapse the same way (the lead metric of the latest evaluation).
    assert [b["collapsed"] for b in batch_recs] == [s["collapsed"] for s in single_recs]
    assert [b["collapsed"] for b in batch_recs] == [False, batch_recs[-1]["eval/hits"] < 0.5]
    # The two seeds of the batch did not train the same thing.
    assert _records(dirs[0])[-1]["policy_loss"] != batch_recs[-1]["policy_loss"]
    # Each seed directory is an ordinary run: its config says its seed, its checkpoint loads.
    setup_b, ts_b = load_run(dirs[1])
    _setup_s, ts_s = load_run(single)
    assert setup_b.run.seed == 5
    for x, y in zip(
        jax.tree_util.tree_leaves(ts_b.actor_params),
        jax.tree_util.tree_leaves(ts_s.actor_params),
        strict=True,
    ):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-3, atol=1e-5)


def test_batch_records_the_diagnostics(cue_env, tmp_path):
    (run_dir,) = train_seeds(_tiny(cue_env), [0], out=tmp_path / "b", max_updates=2)
    (rec,) = _records(run_dir)
    for key in (
        "explained_variance",
        "advantage_std",
        "value_loss",
        "entropy",
        "grad_norm_actor",
        "grad_norm_critic",
        "alive_share",
        "action_share/0_0",
        "action_share/0_1",
        "episode/return",
        "eval/hits",
        "collapsed",
    ):
        assert key in rec, key
    assert rec["action_share/0_0"] + rec["action_share/0_1"] == pytest.approx(1.0, abs=1e-5)
    assert rec["explained_variance"] <= 1.0


def test_parse_seeds_forms_and_errors():
    assert parse_seeds("0-3") == [0, 1, 2, 3]
    assert parse_seeds("5,1,100-102") == [1, 5, 100, 101, 102]
    assert parse_seeds(7) == [7]
    with pytest.raises(ValueError, match="'x' is not a seed"):
        parse_seeds("0,x")
    with pytest.raises(ValueError, match="range '9-2' is empty"):
        parse_seeds("9-2")


def test_collapsed_flags_a_seed_that_ends_doing_nothing():
    assert not collapsed([0.0])  # one evaluation is too early to tell
    assert collapsed([3.0, 0.0])
    assert collapsed([0.0, 0.0, 0.0])
    assert not collapsed([0.0, 0.0, 12.0])


def test_cli_trains_a_seed_batch(cue_env, tmp_path, capsys):
    import yaml

    from stigmax.cli import main

    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump(_tiny(cue_env)))
    out = tmp_path / "batch"
    assert (
        main(["train", str(config), "--seeds", "1-2", "--out", str(out), "--max-updates", "2"]) == 0
    )
    printed = capsys.readouterr().out
    assert f"run: {out / 'seed_1'}" in printed and f"run: {out / 'seed_2'}" in printed
    assert [r["seed"] for r in _records(out / "seed_2")] == [2]
    assert yaml.safe_load((out / "seed_2" / "config.yaml").read_text())["run"]["seed"] == 2
