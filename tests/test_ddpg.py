"""Multi-agent DDPG: target networks, exploration noise (Gaussian and Ornstein-Uhlenbeck), learning a
continuous reach task, the runner end to end and config errors.

One trainer (``trained``) is compiled once (init, one run length) and most tests read its states: its
first chunk of updates acts uniformly at random (``learning_starts``), later ones learn.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stigmax.algos.ddpg import (
    DDPG,
    LEARNER_FIELDS,
    ddpg_policy,
    make_config,
    make_train,
)
from test_sac import ENV, _oracle_and_random_returns
from toy_envs import CueEnv, ReachEnv, offpolicy_config, train_in_chunks

# One worker runs the module (its trainer compiles once) with every other user of ddpg_run.
pytestmark = pytest.mark.xdist_group("ddpg_run")

CONFIG = dict(
    num_envs=8,
    buffer_size=5_000,
    batch_size=128,
    learning_starts=200,  # env steps: the whole first chunk (25 updates x 8 envs) acts randomly
    hidden="64,64",
    updates_per_step=8,
    gamma=0.9,
    actor_lr=1e-3,
    critic_lr=1e-3,
)
CHUNK = 25
CHUNKS = 12


@pytest.fixture(scope="module")
def trained():
    """12 chunks of 25 updates on the reach task (3 slots, slot 0 dead), every state kept."""
    env = ReachEnv(**ENV)
    return train_in_chunks(env, DDPG(env, make_config(CONFIG)), CHUNKS, CHUNK)


def _learner(ts):
    return {f: getattr(ts, f) for f in LEARNER_FIELDS}


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def _tree_equal(a, b) -> None:
    for x, y in zip(_leaves(a), _leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


# ------------------------------------------------------------------------------------------ targets
def test_targets_are_polyak_averages_of_the_online_networks(trained):
    trainer, ts = trained.trainer, trained.states[4]
    # Targets lag the online networks once learning has run for a while.
    for name in ("actor", "critic"):
        online, target = (
            _leaves(getattr(ts, f"{name}_params")),
            _leaves(getattr(ts, f"target_{name}_params")),
        )
        assert any(not np.array_equal(o, t) for o, t in zip(online, target, strict=True))
    batch = ts.buffer.sample(jax.random.PRNGKey(0), 128)
    # Not jitted: op by op the float32 arithmetic is numpy's, so the check is exact (under jit XLA may
    # fuse the average into a multiply-add, one rounding fewer).
    new, info = trainer.learn_step(_learner(ts), batch, jax.random.PRNGKey(1))
    tau = np.float32(trainer.config.tau)
    assert tau == np.float32(0.005)
    for name in ("actor", "critic"):
        online_new = _leaves(new[f"{name}_params"])
        online_old = _leaves(getattr(ts, f"{name}_params"))
        old_target = _leaves(getattr(ts, f"target_{name}_params"))
        new_target = _leaves(new[f"target_{name}_params"])
        for o, t, got in zip(online_new, old_target, new_target, strict=True):
            np.testing.assert_array_equal(got, tau * o + (np.float32(1.0) - tau) * t)
        # The online network did move, and the target is not a copy of it.
        assert any(not np.array_equal(a, b) for a, b in zip(online_new, online_old, strict=True))
        assert any(not np.array_equal(a, b) for a, b in zip(online_new, new_target, strict=True))
    assert int(new["grad_steps"]) == int(ts.grad_steps) + 1
    assert np.isfinite(float(info["critic_loss"])) and np.isfinite(float(info["actor_loss"]))


def test_the_critic_target_reads_the_target_networks(trained):
    """y = r + gamma (1 - done) Q'(s', mu'(s')): changing the online networks leaves y unchanged,
    changing the targets changes it."""
    trainer, ts = trained.trainer, trained.states[4]
    batch = ts.buffer.sample(jax.random.PRNGKey(2), 128)
    learner = _learner(ts)
    target = jax.jit(trainer.critic_target)
    y = np.asarray(target(learner, batch))
    swapped = learner | {
        "actor_params": learner["target_actor_params"],
        "critic_params": learner["target_critic_params"],
    }
    np.testing.assert_array_equal(np.asarray(target(swapped, batch)), y)
    staled = learner | {"target_critic_params": learner["critic_params"]}
    assert not np.allclose(np.asarray(target(staled, batch)), y)
    # Hand-computed from the target networks.
    a2 = trainer.actor.apply(ts.target_actor_params, batch["next_obs"], method="dist").mode()
    q2 = trainer.critic.apply(ts.target_critic_params, batch["next_obs"], a2)[0]
    want = batch["reward"] + 0.9 * (1.0 - batch["done"]) * q2
    np.testing.assert_allclose(y, np.asarray(want), rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------------ exploration
def _collect(trainer, ts, steps, key):
    """``steps`` collection steps from ``ts`` (past learning_starts, no gradient step): the stored
    actions, the actor's noiseless actions on the same observations, and the resets."""
    ts = ts.replace(
        env_steps=jnp.asarray(10**6, jnp.int32),
        runner=ts.runner.replace(noise=trainer.initial_noise()),
    )
    params = trainer.stage_params(jnp.zeros((), jnp.int32))

    def body(runner, k):
        runner_next, rows, _records, done = trainer._env_step(ts.replace(runner=runner), k, params)
        mu = trainer.actor.apply(ts.actor_params, rows["obs"], method="dist").mode()
        return runner_next, (rows["action"], mu, done)

    _, out = jax.lax.scan(body, ts.runner, jax.random.split(key, steps))
    return jax.device_get(out)


@pytest.fixture(scope="module")
def collected(trained):
    """400 steps of 8 envs x 3 agents from the untrained actor, with Gaussian and with OU noise."""
    out = {}
    for noise in ("gaussian", "ou"):
        trainer = DDPG(trained.env, make_config({**CONFIG, "noise": noise}))
        collect = jax.jit(lambda ts, k, t=trainer: _collect(t, ts, 400, k))
        out[noise] = collect(trained.states[0], jax.random.PRNGKey(5))
    return out


def test_evaluation_acts_with_the_tanh_actor(trained):
    ts = trained.states[-1]
    policy = ddpg_policy(trained.env, ts.actor_params, CONFIG)
    obs = 2.0 * jax.random.normal(jax.random.PRNGKey(0), (3, 3))
    carry = policy.init_carry(3)
    a1, _ = policy.act(jax.random.PRNGKey(1), obs, carry)
    a2, _ = policy.act(jax.random.PRNGKey(2), obs, carry)
    unit = trained.trainer.actor.apply(ts.actor_params, obs, method="unit")
    # By hand: tanh of the head on the MLP (Box [-1, 1]: center 0, half 1).
    p = ts.actor_params["params"]
    h = obs
    for layer in sorted(k for k in p["torso"] if k.startswith("dense_")):
        h = jax.nn.relu(h @ p["torso"][layer]["kernel"] + p["torso"][layer]["bias"])
    by_hand = jnp.tanh(h @ p["head"]["kernel"] + p["head"]["bias"])
    np.testing.assert_array_equal(np.asarray(a1), np.asarray(a2))  # no noise at evaluation
    np.testing.assert_allclose(np.asarray(a1), np.asarray(unit), rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(unit), np.asarray(by_hand), rtol=1e-5, atol=1e-5)
    # Rescaled onto another Box: center + half * tanh.
    wide = trained.trainer.actor.clone(low=(-2.0, 0.0), high=(1.0, 3.0))
    boxed = wide.apply(ts.actor_params, obs, method="dist").mode()
    np.testing.assert_allclose(
        np.asarray(boxed), np.array([-0.5, 1.5]) + 1.5 * np.asarray(unit), rtol=1e-5, atol=1e-6
    )


def _lag1(eps, done):
    """Lag-1 correlation of per-(row, dim) series ``eps (T, B, A)``, pairs within an episode."""
    keep = ~np.repeat(done[:-1], 3, axis=1)  # (T-1, E*N): no pair across a reset
    x, y = eps[:-1][keep], eps[1:][keep]
    return np.array([np.corrcoef(x[:, d], y[:, d])[0, 1] for d in range(eps.shape[-1])])


def test_collection_adds_the_configured_noise_inside_the_bounds(collected):
    action, mu, done = collected["gaussian"]
    eps = action - mu
    assert np.all(np.abs(action) <= 1.0)
    # The untrained actor stays well inside the Box, so clipping is rare: the noise is N(0, 0.1^2).
    assert np.abs(mu).max() < 0.7
    np.testing.assert_allclose(eps.std(axis=(0, 1)), 0.1, rtol=0.05)
    np.testing.assert_allclose(eps.mean(axis=(0, 1)), 0.0, atol=0.005)
    assert np.abs(_lag1(eps, done)).max() < 0.05  # independent between steps
    # Every row gets its own noise.
    assert np.abs(np.corrcoef(eps[:, 0, 0], eps[:, 1, 0])[0, 1]) < 0.15


def test_ou_noise_is_autocorrelated_and_restarts_with_episodes(collected):
    action, mu, done = collected["ou"]
    assert np.all(np.abs(action) <= 1.0)
    eps = action - mu  # the OU state, up to the (rare) clipping
    rho = _lag1(eps, done)
    assert np.all(rho > 0.7), rho  # 1 - theta = 0.85
    # Stationary std sigma / sqrt(2 theta - theta^2) = 0.38; episodes of 20 steps from 0 stay below.
    assert 0.2 < eps.std() < 0.4
    # The first step of an episode (after a reset, and the very first) starts from 0: std sigma.
    first = np.concatenate([np.ones((1, 24), bool), np.repeat(done[:-1], 3, axis=1)])
    np.testing.assert_allclose(eps[first].std(), 0.2, rtol=0.1)


# ------------------------------------------------------------------------------------------ learning
def test_ddpg_learns_the_reach_task(trained):
    """300 updates (2,400 environment steps, 2,200 gradient steps): the deterministic policy, rebuilt
    from the config and its parameters and run by the evaluation code, is near the optimum; the
    untrained actor is near random."""
    from stigmax.evaluation.rollout import evaluate

    oracle, random_return = _oracle_and_random_returns()
    assert oracle > -5.0 and random_return < -40.0
    np.testing.assert_allclose(
        np.nanmean(trained.metrics[0]["episode/return"]), random_return, rtol=0.25
    )
    key = jax.random.PRNGKey(7)
    untrained = ddpg_policy(trained.env, trained.states[0].actor_params, CONFIG)
    untrained = evaluate(trained.env, untrained, key, 256)
    policy = ddpg_policy(trained.env, trained.states[-1].actor_params, CONFIG)
    greedy = float(np.mean(evaluate(trained.env, policy, key, 256)["return"]))
    before = float(np.mean(untrained["return"]))
    assert before < oracle - 20.0, before  # random init is far from the optimum
    assert greedy > oracle - 2.0, (greedy, oracle, before)
    final = trained.states[-1]
    assert int(final.grad_steps) == (300 - 25) * 8 and int(final.env_steps) == 2400
    assert np.all(trained.metrics[0]["learning"] == 0.0) and np.all(trained.metrics[-1]["learning"])


# ------------------------------------------------------------------------------------------ runner
def test_ddpg_runs_through_the_runner_and_loads_as_a_policy(reach_env, ddpg_run):
    import stigmax
    from stigmax.training import build, load_run
    from stigmax.training.runlog import MetricsLog

    setup, ts = load_run(ddpg_run)
    assert isinstance(setup.trainer, DDPG) and setup.config["algorithm"] == "ddpg"
    assert setup.config["algo"]["noise"] == "ou" and setup.config["algo"]["actor_lr"] == 1e-3
    assert int(ts.update) == 6 and int(ts.buffer.size) == 6 * 4
    # Learning needs 4 env steps and 8 rows: from update 3 on (4 env steps done after update 2).
    assert int(ts.grad_steps) == 2 * (6 - 2)
    assert ts.runner.noise.shape == (4, 2)
    records = MetricsLog.read(ddpg_run / "metrics.jsonl")
    assert "eval/return" in records[-1] and "critic_loss" in records[-1]
    policy = stigmax.load_policy(ddpg_run)
    obs, _ = policy.env.reset(jax.random.PRNGKey(0))
    actions, _ = policy.act(jax.random.PRNGKey(1), obs, policy.init_carry(2))
    assert actions.shape == (2, 2) and np.all(np.abs(np.asarray(actions)) <= 1.0)
    mu = setup.trainer.actor.apply(ts.actor_params, obs, method="dist").mode()
    np.testing.assert_array_equal(np.asarray(actions), np.asarray(mu))
    config = offpolicy_config("ddpg", noise="ou")
    with pytest.raises(ValueError, match=r"ddpg: unknown key 'alpha_lr'"):
        build({**config, "algo": {"alpha_lr": 1e-3}})
    with pytest.raises(ValueError, match=r"ddpg: 'noise' = 'pink'.*one of 'gaussian', 'ou'"):
        build({**config, "algo": {"noise": "pink"}})
    with pytest.raises(ValueError, match=r"'algorithm' = 'td3' is not one of ddpg, mappo, sac"):
        build({**config, "algorithm": "td3"})


def test_resume_continues_exactly_with_the_ou_noise_state(reach_env, ddpg_run, tmp_path):
    """6 updates straight (the shared run) equal 3 updates, a checkpoint, a resume in a new
    ``train`` call and 3 more, bit for bit: parameters, targets, optimisers, buffer, counters and
    the Ornstein-Uhlenbeck state of every agent. The noise state at the checkpoint is mid-episode
    (not the zeros a fresh episode starts from) and matters: resuming from zeros instead diverges."""
    from stigmax.training import load_run, train

    half = train(offpolicy_config("ddpg", noise="ou"), out=tmp_path / "half", max_updates=3)
    setup, mid = load_run(half)
    assert int(mid.update) == 3 and int(mid.grad_steps) == 2  # learning ran before the checkpoint
    noise = np.asarray(mid.runner.noise)
    # 3 steps into the 4-step episodes: every agent's process has moved off zero.
    assert noise.shape == (4, 2) and np.all(noise != 0.0)
    train(None, resume=half)
    _, a = load_run(ddpg_run)
    _, b = load_run(half)
    assert int(a.update) == int(b.update) == 6 and int(b.grad_steps) == 2 * (6 - 2)
    leaves_a = jax.tree_util.tree_flatten_with_path(a)[0]
    leaves_b = jax.tree_util.tree_leaves(b)
    for (path, x), y in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=str(path))
    np.testing.assert_array_equal(np.asarray(a.runner.noise), np.asarray(b.runner.noise))
    assert np.any(np.asarray(b.runner.noise) != 0.0)
    # The same 3 updates from the checkpoint with the noise state zeroed end elsewhere: update 4
    # acts with other noise (the processes restart with the episodes after it), so other actions
    # are stored and learned from. The noise state is part of what a resume has to restore.
    run = jax.jit(setup.trainer.run, static_argnums=1)
    kept, _ = run(mid, 3)
    _tree_equal(kept, b)  # the direct run is the runner's
    lost, _ = run(mid.replace(runner=mid.runner.replace(noise=jnp.zeros_like(mid.runner.noise))), 3)
    rows = slice(3 * 4, 4 * 4)  # update 4's rows: 2 arenas x 2 agents
    assert not np.array_equal(lost.buffer.data["action"][rows], b.buffer.data["action"][rows])
    for name in ("actor_params", "critic_params"):
        assert any(
            not np.array_equal(x, y)
            for x, y in zip(_leaves(getattr(lost, name)), _leaves(getattr(b, name)), strict=True)
        ), name


def test_config_defaults_errors_and_the_preset():
    from pathlib import Path

    from stigmax.training import build, load_config

    cfg = make_config()
    assert (cfg.actor_lr, cfg.critic_lr, cfg.tau, cfg.gamma) == (1e-3, 1e-3, 0.005, 0.99)
    assert (cfg.noise, cfg.noise_std, cfg.ou_theta, cfg.ou_sigma) == ("gaussian", 0.1, 0.15, 0.2)
    assert cfg.hidden_sizes == (256, 256) and cfg.critic_input == "local"
    with pytest.raises(
        ValueError, match=r"ddpg: unknown key 'noise_sdt'.*Did you mean 'noise_std'"
    ):
        make_config({"noise_sdt": 0.2})
    with pytest.raises(ValueError, match=r"ddpg: 'ou_theta' = 2\.0 is out of range"):
        make_config({"ou_theta": 2.0})
    with pytest.raises(ValueError, match=r"ddpg: 'batch_size' = 512 must not exceed 'buffer_size'"):
        make_config({"batch_size": 512, "buffer_size": 100})
    with pytest.raises(ValueError, match="DDPG needs a 1-D Box action space; cuetest-v0 has"):
        DDPG(CueEnv(), cfg)
    with pytest.raises(ValueError, match=r"ddpg: 'buffer_size' = 10 must hold one step"):
        DDPG(ReachEnv(), make_config({"buffer_size": 10, "batch_size": 4}))
    with pytest.raises(ValueError, match="ddpg: make_train needs an env"):
        make_train({})
    train = make_train(
        {"num_envs": 4, "total_env_steps": 100, "critic_input": "global"}, ReachEnv()
    )
    assert train.trainer.num_updates == 25
    # A centralised critic reads global state + observation: its state shapes, without compiling.
    shapes = jax.eval_shape(train.trainer.init, jax.random.PRNGKey(0))
    kernel = shapes.critic_params["params"]["q_0"]["MLP_0"]
    first = kernel[sorted(kernel)[0]]["kernel"].shape
    assert first[0] == 5 + 3 + 2 and shapes.runner.noise is None
    assert "next_state" in shapes.buffer.data
    # The preset builds (env, trainer, validated settings) without training.
    preset = Path(__file__).resolve().parent.parent / "configs/train/flocking_ddpg.yaml"
    setup = build(load_config(preset))
    assert isinstance(setup.trainer, DDPG) and setup.config["env"] == "flocking-v0"
