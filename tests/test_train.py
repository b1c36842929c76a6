"""The MAPPO trainer and its runner: done conventions, chunked replay, masking, learning, curriculum,
exact resume, config errors, the NaN guard and load_policy; continuous (Box) actions end to end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from fast_jit import fast_jit
from stigmax.algos import curriculum as cur
from stigmax.algos.mappo import MAPPO, make_config, make_train
from stigmax.algos.ppo_core import chunk_sequences, chunk_start_carries
from stigmax.core.policy import Policy
from stigmax.core.spaces import Box
from toy_envs import CueEnv, ReachEnv, mappo_cue_config

TINY = dict(
    num_envs=4,
    rollout_len=10,
    chunk_len=5,
    epochs=2,
    hidden=16,
    layer_norm=False,
    total_env_steps=4 * 10 * 4,
)


@pytest.fixture(scope="module")
def cue_rollout():
    """One rollout of 10 steps on 4-step episodes (resets fall inside chunks), agent 0 dead."""
    env = CueEnv(num_agents=2, max_steps=4, dead_agents=1)
    trainer = MAPPO(env, make_config(TINY))
    ts = fast_jit(trainer.init)(jax.random.PRNGKey(0))

    def roll(ts):
        return trainer._rollout(ts, ts.key, trainer.stage_params(ts.curriculum.stage))

    _runner, traj, _last_value, episodes = fast_jit(roll)(ts)
    return trainer, ts, traj, episodes


def _per_agent(x, trainer):
    """(T, B) -> (T, E, N)."""
    return np.asarray(x).reshape(x.shape[0], trainer.config.num_envs, trainer.num_agents)


@pytest.mark.xdist_group("train_cue_rollout")
def test_hidden_state_resets_on_the_previous_steps_done(cue_rollout):
    trainer, _, traj, episodes = cue_rollout
    reset = _per_agent(traj.reset, trainer)
    starts = np.zeros(10, bool)
    starts[[0, 4, 8]] = True  # 4-step episodes from t = 0
    assert np.all(reset == starts[:, None, None])
    # resets[t] is exactly the episode_done of step t - 1 (True before the first step).
    dones = np.asarray(episodes["dones"])  # (T, E)
    np.testing.assert_array_equal(reset[1:, :, 0], dones[:-1])


@pytest.mark.xdist_group("train_cue_rollout")
def test_gae_dones_are_terminations_and_truncations_are_separate(cue_rollout):
    trainer, _, traj, _ = cue_rollout
    term = _per_agent(traj.terminated, trainer)
    trunc = _per_agent(traj.truncated, trainer)
    ends = np.zeros(10, bool)
    ends[[3, 7]] = True
    # The live agent is never terminated; its episodes are cut by the time limit at t = 3, 7.
    assert not term[:, :, 1].any()
    np.testing.assert_array_equal(trunc[:, :, 1], np.broadcast_to(ends[:, None], (10, 4)))
    # The dead agent is terminated on every step and never counted as truncated.
    assert term[:, :, 0].all() and not trunc[:, :, 0].any()
    # Truncated steps bootstrap from the critic's value of the pre-reset state; others carry 0.
    final = _per_agent(traj.final_value, trainer)
    assert np.all(final[~ends] == 0.0)
    assert np.all(final[ends][:, 1] != 0.0)


@pytest.mark.xdist_group("train_cue_rollout")
def test_dead_agents_are_masked(cue_rollout):
    trainer, _, traj, _ = cue_rollout
    alive = _per_agent(traj.alive, trainer)
    assert not alive[:, :, 0].any() and alive[:, :, 1].all()
    assert np.all(_per_agent(traj.reward, trainer)[:, :, 0] == 0.0)


@pytest.mark.xdist_group("train_cue_rollout")
def test_chunks_replay_the_rollout_exactly(cue_rollout):
    """Training chunks started from the stored hidden states, with the chunk's own resets, give the
    log-probabilities and values recorded while acting: the reset convention holds end to end."""
    trainer, ts, traj, _ = cue_rollout
    data = {"obs": traj.obs, "gs": traj.critic_in, "reset": traj.reset, "action": traj.action}
    chunks = chunk_sequences(data, trainer.config.chunk_len)
    h_actor = chunk_start_carries(traj.actor_h, trainer.config.chunk_len)
    h_critic = chunk_start_carries(traj.critic_h, trainer.config.chunk_len)
    _, dist = trainer.actor.apply(ts.actor_params, h_actor, chunks["obs"], chunks["reset"])
    _, values = trainer.critic.apply(ts.critic_params, h_critic, chunks["gs"], chunks["reset"])
    want = chunk_sequences({"lp": traj.log_prob, "v": traj.value}, trainer.config.chunk_len)
    np.testing.assert_allclose(dist.log_prob(chunks["action"]), want["lp"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(values, want["v"], rtol=1e-5, atol=1e-5)
    # Without the resets the replay differs: the reset inside the chunks matters.
    no_reset = jnp.zeros_like(chunks["reset"]).at[0].set(chunks["reset"][0])
    _, dist2 = trainer.actor.apply(ts.actor_params, h_actor, chunks["obs"], no_reset)
    assert not np.allclose(dist2.log_prob(chunks["action"]), want["lp"], atol=1e-5)


# ------------------------------------------------------------------------------------------ learning
LEARN = dict(
    num_envs=16,
    rollout_len=20,
    chunk_len=10,
    epochs=4,
    hidden=32,
    layer_norm=False,
    actor_lr=3e-3,
    critic_lr=3e-3,
    ent_coef=0.0,
    total_env_steps=16 * 20 * 120,
)


@pytest.mark.parametrize("recurrent", [True, False])
def test_recurrent_mappo_learns_the_cue_memory_task(recurrent):
    """Recalling a cue seen once needs memory: recurrent MAPPO gets near every step right within a
    tiny budget, while a feed-forward policy learns the first step only: 1 + (L - 1) / 2 of L.

    A policy that learned nothing scores 0.5 (the cue is a fair coin), the feed-forward optimum 0.6.
    The late score is the mean over the last 10 updates' 640 episodes (6,400 agent-steps): its
    standard deviation is at most 0.011 (later steps all guessed alike within an episode; 0.006 if
    sampled evenly), so the bound 0.55, halfway, is 4.5 standard deviations from either. The first
    step is read off the trained actor directly: the cue's own action is near-certain (an untrained
    actor gives it 0.5).
    """
    from stigmax.policies.learned import LearnedPolicy

    env = CueEnv(num_agents=2, max_steps=5)
    train = make_train({**LEARN, "recurrent": recurrent}, env)
    ts, metrics = jax.jit(train)(jax.random.PRNGKey(1))
    hits = np.asarray(metrics["episode/hits"])  # per update, mean over its 64 episodes: at most 10
    late = np.nanmean(hits[-10:]) / 10.0
    early = np.nanmean(hits[:5]) / 10.0
    assert early < 0.65, early  # chance is 0.5 (after the first step)
    if recurrent:
        assert late > 0.9, late
    else:
        assert 0.55 < late < 0.66, late  # learns the first step only
    # First step (obs [first, cue, time] = [1, +-1, 0]): the probability of acting with the cue.
    policy = LearnedPolicy(env, train.trainer.actor, ts.actor_params, deterministic=False)
    obs = jnp.array([[1.0, 1.0, 0.0], [1.0, -1.0, 0.0]])
    _, dist = train.trainer.actor.apply(
        ts.actor_params, policy.init_carry(2), obs, jnp.ones(2, bool), method="step"
    )
    p_cue = np.exp(np.asarray(dist.log_prob(jnp.array([[1], [0]]))))  # (N, 1) sub-actions
    assert np.all(p_cue > 0.9), p_cue  # an untrained actor: about 0.5 each


# ------------------------------------------------------------------------------------------ curriculum
def test_curriculum_ring_buffer_window_and_promotion():
    env = CueEnv()
    tables = cur.compile_curriculum(
        cur.Curriculum(
            stages=(
                cur.Stage("a", {"max_steps": 3}, metric="hits", threshold=2.0),
                cur.Stage("b", {"max_steps": 4}, budget=100),
                cur.Stage("c", {}),
            ),
            window=3,
        ),
        env,
        ("hits", "return"),
    )
    np.testing.assert_array_equal(tables.params.max_steps, [3, 4, 5])
    s = cur.init_curriculum_state(tables)
    recs = jnp.array([[1.0, 0], [5.0, 0], [3.0, 0], [9.0, 0]])
    s = cur.record_episodes(s, recs[:2], jnp.array([True, False]))
    assert int(s.count) == 1 and float(cur.windowed_mean(s, jnp.int32(0))) == 1.0
    assert not bool(cur.should_promote(s, tables))  # window not full yet
    s = cur.record_episodes(s, recs, jnp.array([False, True, True, True]))
    # The ring buffer keeps the last 3 finished episodes: 5, 3, 9 (the 1 was overwritten).
    assert int(s.count) == 3
    np.testing.assert_allclose(float(cur.windowed_mean(s, jnp.int32(0))), (5 + 3 + 9) / 3)
    assert bool(cur.should_promote(s, tables))
    s = cur.advance(s, jnp.bool_(True))
    assert int(s.stage) == 1 and int(s.count) == 0
    assert not bool(cur.should_promote(s, tables))
    s = s.replace(stage_steps=jnp.int32(100))
    assert bool(cur.should_promote(s, tables))  # budget
    s = cur.advance(s, jnp.bool_(True)).replace(stage_steps=jnp.int32(10**6))
    assert int(s.stage) == 2 and not bool(cur.should_promote(s, tables))  # last stage stays


def test_curriculum_promotes_inside_the_jitted_trainer():
    env = CueEnv(num_agents=2, max_steps=5)
    curriculum = cur.Curriculum(
        stages=(
            cur.Stage("short", {"max_steps": 2}, budget=4 * 10 * 2),
            cur.Stage("long", {"max_steps": 5}),
        ),
        window=2,
    )
    train = make_train({**TINY, "total_env_steps": 4 * 10 * 4}, env, curriculum)
    ts, metrics = fast_jit(train)(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(metrics["stage"]), [0, 1, 1, 1])
    np.testing.assert_array_equal(np.asarray(metrics["promoted"]), [0, 1, 0, 0])
    # Stage 0 ran 2-step episodes (5 per env per rollout), stage 1 the 5-step ones.
    np.testing.assert_array_equal(np.asarray(metrics["episodes"]), [20, 20, 8, 8])
    assert int(ts.curriculum.stage) == 1


def test_curriculum_config_errors_name_the_stage_and_key():
    env = CueEnv()
    with pytest.raises(ValueError, match=r"stage 0 \('x'\).*unknown key 'max_step'"):
        cur.compile_curriculum(
            cur.Curriculum((cur.Stage("x", {"max_step": 3}),)), env, ("hits", "return")
        )
    with pytest.raises(ValueError, match="unknown metric 'food'; allowed: hits, return"):
        cur.compile_curriculum(
            cur.Curriculum((cur.Stage("x", metric="food", threshold=1.0),)), env, ("hits", "return")
        )
    with pytest.raises(ValueError, match="'metric' and 'threshold' go together"):
        cur.Stage("x", metric="hits")
    with pytest.raises(ValueError, match="unknown key 'stage'"):
        cur.Curriculum.from_dict({"stage": []})


def test_foraging_curriculum_preset_has_17_stages_in_3_phases():
    from stigmax.training import build, load_config

    setup = build(load_config(Path(__file__).parents[1] / "configs/train/foraging_curriculum.yaml"))
    names = [n for p in setup.phases for n in p.trainer.tables.stage_names]
    assert len(names) == 17
    assert [sum(n.startswith(f"p{i}-") for n in names) for i in (1, 2, 3)] == [6, 5, 6]
    assert [p.env.num_agents for p in setup.phases] == [1, 8, 16]
    small = np.asarray(setup.phases[1].trainer.tables.params.num_active_agents)
    assert np.all(np.diff(small) >= 0) and small[0] == 2 and small[-1] == 8
    # The last stage is the default scenario: what evaluation and load_policy target.
    last = setup.phases[-1].trainer.tables
    assert last.stage_names[-1] == "p3-target"
    assert int(last.params.num_active_agents[-1]) == 0 and setup.env.num_agents == 16


def test_split_phases_groups_stages_by_static_settings():
    stages = (
        cur.Stage("a", env_config={"num_agents": 1}, num_envs=8),
        cur.Stage("b", {"max_steps": 3}, env_config={"num_agents": 1}, num_envs=8),
        cur.Stage("c"),
        cur.Stage("d", {"max_steps": 4}),
    )
    phases = cur.split_phases(cur.Curriculum(stages, window=3))
    assert [[s.name for s in p.stages] for p in phases] == [["a", "b"], ["c", "d"]]
    assert all(p.window == 3 for p in phases)
    with pytest.raises(ValueError, match="several phases"):
        MAPPO(CueEnv(), make_config(TINY), cur.Curriculum(stages))


# ------------------------------------------------------------------------------------------ config
def test_config_errors_are_clear():
    from stigmax.training import apply_overrides, build, default_config

    base = default_config()
    with pytest.raises(ValueError, match=r"unknown key 'algos'.*Did you mean 'algo'"):
        apply_overrides(base, {"algos.epochs": 3})
    with pytest.raises(ValueError, match=r"mappo: unknown key 'epoch'.*Did you mean 'epochs'"):
        build(apply_overrides(base, {"algo.epoch": 3}))
    with pytest.raises(ValueError, match=r"'clip_eps' = 2\.0 is out of range"):
        build(apply_overrides(base, {"algo.clip_eps": 2.0}))
    with pytest.raises(ValueError, match="'rollout_len' = 15 must be a multiple of 'chunk_len'"):
        make_config({"rollout_len": 15, "chunk_len": 10})
    with pytest.raises(ValueError, match="foraging-v0: unknown key 'num_agent'"):
        build(apply_overrides(base, {"env_config.num_agent": 3}))
    with pytest.raises(ValueError, match="run: 'log_every' must be an integer"):
        build(apply_overrides(base, {"run.log_every": "often"}))


# ------------------------------------------------------------------------------------------ runner
def _runner_config(**algo):
    return {
        "env": "cuetest-v0",
        "env_config": {"num_agents": 2, "max_steps": 4},
        "algo": {**TINY, "total_env_steps": 4 * 10 * 6, **algo},
        "run": {
            "log_every": 2,
            "eval_every": 2,
            "eval_episodes": 2,
            "checkpoint_every": 2,
            "progress": False,
        },
    }


@pytest.mark.xdist_group("mappo_cue_run")
def test_resume_continues_exactly_across_a_phase_switch(cue_env, mappo_cue_run, tmp_path):
    """The shared run trained 6 updates straight (phase A 8 one-agent arenas for 4, phase B 4
    two-agent arenas for 2); 2 updates, a resume and 4 more give the same state bit for bit."""
    from stigmax.training import load_run, train
    from stigmax.training.runlog import MetricsLog

    straight = mappo_cue_run
    half = train(mappo_cue_config(), out=tmp_path / "half", max_updates=2)
    assert load_run(half)[1].update == 2
    train(None, resume=half)  # switches phase at update 4, after the resume
    _, a = load_run(straight)
    setup, b = load_run(half)
    assert int(a.update) == int(b.update) == 6 and int(b.env_steps) == 400
    assert b.runner.obs.shape[:2] == (4, 2)  # phase B's arenas
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # The run directory holds everything; the resumed run's metrics log has no duplicate lines.
    for name in ("config.yaml", "metrics.jsonl", "tb", "checkpoints"):
        assert (half / name).exists(), name
    records = MetricsLog.read(half / "metrics.jsonl")
    assert [r["update"] for r in records] == [2, 4, 6]
    assert [r["phase"] for r in records] == [0, 0, 1]
    assert all("eval/hits" in r for r in records)
    assert [p.env.num_agents for p in setup.phases] == [1, 2]
    with pytest.raises(ValueError, match="already holds a run"):
        train(_runner_config(), out=half)
    with pytest.raises(ValueError, match="takes no overrides"):
        train(None, {"algo.epochs": 3}, resume=half)


def test_nan_guard_stops_before_writing_a_checkpoint(cue_env, tmp_path):
    from stigmax.training import train
    from stigmax.training.runlog import NonFiniteError

    config = _runner_config()
    config["env_config"]["nan_reward"] = True
    with pytest.raises(NonFiniteError, match=r"update 2: .* is nan"):
        train(config, out=tmp_path / "nan")
    assert not any((tmp_path / "nan" / "checkpoints").glob("[0-9]*"))


@pytest.mark.xdist_group("mappo_cue_run")
def test_load_policy_acts_like_a_scripted_policy(cue_env, mappo_cue_run, tmp_path):
    import stigmax
    from stigmax.evaluation.rollout import evaluate
    from stigmax.training import make_policy

    run = mappo_cue_run
    policy = stigmax.load_policy(run)
    env = policy.env
    carry = policy.init_carry(env.num_agents)
    obs, _ = env.reset(jax.random.PRNGKey(0))
    actions, carry = policy.act(jax.random.PRNGKey(1), obs, carry)
    assert actions.shape == (2,) and carry.shape == (2, 16)
    # Evaluation treats it like any policy; make_policy accepts the run directory too.
    metrics = evaluate(env, make_policy(str(run), env), jax.random.PRNGKey(2), 3)
    assert metrics["hits"].shape == (3,)
    with pytest.raises(
        ValueError,
        match=r"expects observations of \d+ features, but foraging-v0 gives \d+ \(widths",
    ):
        stigmax.load_policy(run, env=stigmax.make("foraging-v0"))
    # `stigmax run` rolls the trained swarm out like any named policy.
    from stigmax.cli import main

    out = tmp_path / "eval"
    argv = ["run", "cuetest-v0", "--policy", str(run), "--episodes", "2", "--out", str(out)]
    assert main([*argv, "--set", "max_steps=4"]) == 0
    (result,) = json.loads((out / "metrics.json").read_text()).values()
    assert len(result["episodes"]["hits"]) == 2
    # --sample: the trained policy samples; scripted names ignore it.
    from stigmax.cli import make_cli_policy

    assert make_cli_policy(str(run), env).deterministic
    assert not make_cli_policy(str(run), env, sample=True).deterministic
    assert type(make_cli_policy("random", env, sample=True)).__name__ == "RandomPolicy"
    assert main([*argv, "--set", "max_steps=4", "--sample"]) == 0


# ------------------------------------------------------------------------------------------ devices
SHARD_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax, numpy as np
    sys.path.insert(0, {tests!r})
    from fast_jit import fast_jit
    from toy_envs import CueEnv
    from stigmax.algos.mappo import make_train
    from stigmax.jaxcache import enable_compilation_cache
    enable_compilation_cache({cache!r})
    assert len(jax.devices()) == 2, jax.devices()
    env = CueEnv(num_agents=2, max_steps=4)
    cfg = {cfg!r}
    out = {{}}
    for shard in (True, False):
        train = make_train({{**cfg, "shard": shard}}, env)
        ts, _ = fast_jit(train)(jax.random.PRNGKey(3))  # both programs: the same light XLA options
        out[shard] = ts
    devices = len(out[True].runner.obs.sharding.device_set)
    diff = max(
        float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
        for a, b in zip(jax.tree_util.tree_leaves(out[True].actor_params),
                        jax.tree_util.tree_leaves(out[False].actor_params))
    )
    print(json.dumps({{"devices": devices, "max_diff": diff}}))
    """
)


def test_sharded_training_on_two_cpu_devices_matches_one_device():
    tests, cache = Path(__file__).resolve().parent, jax.config.jax_compilation_cache_dir
    script = SHARD_SCRIPT.format(tests=str(tests), cache=cache, cfg=TINY)
    flags = os.environ.get("XLA_FLAGS", "")  # conftest's light options, if set
    env = {**os.environ, "XLA_FLAGS": f"{flags} --xla_force_host_platform_device_count=2".strip()}
    out = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600
    )
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["devices"] == 2
    assert result["max_diff"] < 1e-4, result


def test_train_config_presets_validate():
    from stigmax.training import build, load_config

    root = Path(__file__).parents[1] / "configs" / "train"
    presets = sorted(root.glob("*.yaml"))
    assert {p.stem for p in presets} >= {"foraging", "foraging_ippo", "foraging_curriculum"}
    for path in presets:
        setup = build(load_config(path))
        assert yaml.safe_load(yaml.safe_dump(setup.config)) == setup.config
    assert build(load_config(root / "foraging_ippo.yaml")).trainer.config.critic == "local"


# ------------------------------------------------------------------------------------------ continuous
class _ClipSpyReachEnv(ReachEnv):
    """ReachEnv that reports the largest |action| it was handed, to see what the trainer sends."""

    def step_env(self, key, state, actions, params):
        out = super().step_env(key, state, actions, params)
        out[5]["metrics"]["max_abs_action"] = jnp.max(jnp.abs(actions))
        return out


@pytest.fixture(scope="module")
def reach_rollout():
    """One rollout of a recurrent MAPPO with a Gaussian head on 2-D actions in [-1, 1]."""
    env = _ClipSpyReachEnv(num_agents=2, max_steps=5)
    trainer = MAPPO(env, make_config({**TINY, "log_std_init": 0.0}))  # std 1: many samples past ±1
    ts = fast_jit(trainer.init)(jax.random.PRNGKey(0))

    def roll(ts):
        return trainer._rollout(ts, ts.key, trainer.stage_params(ts.curriculum.stage))

    _runner, traj, _last_value, episodes = fast_jit(roll)(ts)
    return trainer, ts, traj, episodes


@pytest.mark.xdist_group("train_reach_rollout")
def test_continuous_rollout_shapes_dtypes_and_clipping(reach_rollout):
    trainer, ts, traj, episodes = reach_rollout
    t, b = trainer.config.rollout_len, trainer.batch
    assert trainer.continuous and trainer.actor.continuous_dim == 2
    assert traj.action.shape == (t, b, 2) and traj.action.dtype == jnp.float32
    assert traj.log_prob.shape == (t, b) and traj.log_prob.dtype == jnp.float32
    assert traj.actor_h.shape == (t, b, 16) and traj.obs.shape == (t, b, 3)
    np.testing.assert_array_equal(ts.actor_params["params"]["head"]["log_std"], [0.0, 0.0])
    # The stored actions are the unclipped samples; the env only ever saw them clipped to [-1, 1].
    actions = np.asarray(traj.action)
    assert np.mean(np.abs(actions) > 1.0) > 0.1
    seen = np.asarray(episodes["records"])[..., trainer.metric_names.index("max_abs_action")]
    assert seen.max() <= 1.0 and seen.max() > 0.99
    # Replaying the chunks reproduces the stored log-probs of the unclipped samples exactly; the
    # clipped actions would give other values (a biased ratio), wherever a sample was clipped.
    data = {"obs": traj.obs, "reset": traj.reset, "action": traj.action, "lp": traj.log_prob}
    chunks = chunk_sequences(data, trainer.config.chunk_len)
    h0 = chunk_start_carries(traj.actor_h, trainer.config.chunk_len)
    _, dist = trainer.actor.apply(ts.actor_params, h0, chunks["obs"], chunks["reset"])
    np.testing.assert_allclose(dist.log_prob(chunks["action"]), chunks["lp"], rtol=1e-5, atol=1e-5)
    clipped = jnp.clip(chunks["action"], -1.0, 1.0)
    was_clipped = np.any(np.abs(np.asarray(chunks["action"])) > 1.0, axis=-1)
    lp_clipped = np.asarray(dist.log_prob(clipped))
    assert np.all(np.abs(lp_clipped - np.asarray(chunks["lp"]))[was_clipped] > 1e-4)


@pytest.mark.xdist_group("train_reach_rollout")
def test_continuous_update_metrics_are_finite(reach_rollout):
    trainer, ts, _, _ = reach_rollout
    new_ts, metrics = fast_jit(trainer.update)(ts)
    assert int(new_ts.update) == 1
    for name in ("policy_loss", "value_loss", "entropy", "approx_kl", "action_std"):
        assert np.isfinite(float(metrics[name])), name
    # Entropy of a 2-D Gaussian with std 1 (before this update's step): 2 · ½ log(2πe).
    np.testing.assert_allclose(float(metrics["entropy"]), np.log(2 * np.pi * np.e), rtol=0.02)
    assert float(metrics["action_std"]) != 1.0  # the update moved the log-std


class _StationaryReachEnv(ReachEnv):
    """ReachEnv observing only the offset to its target: a stationary task for the learning test.

    ReachEnv's time feature reads 1.0 only in an episode's final observation, which the critic never
    trains on but bootstraps from at the time limit; over long runs that extrapolated value misleads
    the last steps' advantages (PPO then slowly unlearns, ~100+ updates in). Without it, bootstrapping
    at the time limit is exact and the test measures the Gaussian policy alone.
    """

    def _obs(self, state, params):
        return state.target - state.pos

    def observation_space(self, params=None):
        return Box(-2.0, 2.0, (2,))


class _GreedyReacher(Policy):
    """The optimal policy: per axis, the largest step towards the target that does not overshoot."""

    name = "greedy-reacher"

    def act(self, key, obs, carry):
        return jnp.clip(obs / self.env.default_params.step_size, -1.0, 1.0), carry


REACH_LEARN = dict(
    num_envs=16,
    rollout_len=16,
    chunk_len=16,
    epochs=4,
    hidden=32,
    layer_norm=False,
    recurrent=False,
    actor_lr=3e-3,
    critic_lr=3e-3,
    ent_coef=0.0,
    total_env_steps=16 * 16 * 100,
)


def test_mappo_learns_continuous_reaching():
    """Steering to a target with 2-D actions in [-1, 1]: from the random policy's return to within a
    few percent of the optimum's, in 100 small updates.

    Fails if the Gaussian's log-prob ignored the action (no gradient for the mean: the return stays
    near the random one) or the advantage sign were flipped (agents learn to run away).
    """
    from stigmax.core.policy import RandomPolicy
    from stigmax.evaluation.rollout import evaluate
    from stigmax.policies.learned import LearnedPolicy

    env = _StationaryReachEnv(num_agents=4, max_steps=16)
    train = make_train(REACH_LEARN, env)
    ts, metrics = jax.jit(train)(jax.random.PRNGKey(0))

    def score(policy):  # the same 64 episodes for every policy: a paired comparison
        return float(np.mean(evaluate(env, policy, jax.random.PRNGKey(5), 64)["return"]))

    best, random = score(_GreedyReacher(env)), score(RandomPolicy(env))
    greedy = score(LearnedPolicy(env, train.trainer.actor, ts.actor_params))  # the clipped mean
    returns = np.asarray(metrics["episode/return"])  # sampled actions, per episode, all 4 agents
    early, late = float(np.mean(returns[:3])), float(np.mean(returns[-10:]))
    gap = best - random  # about 58
    print(
        f"random {random:.2f} optimum {best:.2f} early {early:.2f} late {late:.2f} "
        f"greedy {greedy:.2f}"
    )
    assert early < random + 0.3 * gap, early
    assert late > best - 0.15 * gap, late  # still exploring
    assert greedy > best - 0.05 * gap, greedy
    std = np.asarray(metrics["action_std"])
    assert std[-1] < 0.4 < 0.6 < std[0], std[[0, -1]]  # from exp(-0.5) = 0.61: exploring less


def test_log_std_init_is_validated():
    assert make_config().log_std_init == -0.5
    with pytest.raises(ValueError, match=r"'log_std_init' = 3\.0 is out of range"):
        make_config({"log_std_init": 3.0})


def test_continuous_run_trains_loads_greedily_and_exports(reach_env, tmp_path):
    import stigmax
    from stigmax import export as X
    from stigmax.evaluation.rollout import evaluate
    from stigmax.training import load_run, train
    from stigmax.training.runlog import MetricsLog

    config = _runner_config()
    config["env"] = reach_env
    config["env_config"] = {"num_agents": 2, "max_steps": 4}
    run = train(config, {"algo.log_std_init": -1.0}, out=tmp_path / "run", max_updates=2)
    setup, ts = load_run(run)
    assert setup.config["algo"]["log_std_init"] == -1.0
    records = MetricsLog.read(run / "metrics.jsonl")
    assert "action_std" in records[-1] and "eval/return" in records[-1]

    policy = stigmax.load_policy(run)
    env = policy.env
    obs, _ = env.reset(jax.random.PRNGKey(0))
    carry = policy.init_carry(env.num_agents)
    actions, carry = policy.act(jax.random.PRNGKey(1), obs, carry)
    assert actions.shape == (2, 2) and actions.dtype == jnp.float32 and carry.shape == (2, 16)
    # Greedy acting is the Gaussian's mean, clipped to the Box.
    no_reset = jnp.zeros((2,), bool)
    _, dist = setup.trainer.actor.apply(
        ts.actor_params, policy.init_carry(2), obs, no_reset, method="step"
    )
    np.testing.assert_allclose(actions, np.clip(np.asarray(dist.mean), -1.0, 1.0), atol=1e-6)
    sampled, _ = stigmax.load_policy(run, deterministic=False).act(
        jax.random.PRNGKey(2), obs, policy.init_carry(2)
    )
    assert not np.allclose(sampled, actions) and np.all(np.abs(np.asarray(sampled)) <= 1.0)
    assert evaluate(env, policy, jax.random.PRNGKey(3), 2)["return"].shape == (2,)

    # ONNX export writes the greedy action: the Gaussian's mean clipped to the Box.
    out = tmp_path / "policy.onnx"
    report = X.export_onnx(run, out)
    assert report.spec.head == "gaussian" and report.float_max_error <= 1e-5
    exported, _ = X.session(out).run(
        ["actions", "h_out"], {"obs": np.asarray(obs), "h_in": np.asarray(policy.init_carry(2))}
    )
    np.testing.assert_allclose(exported, actions, atol=1e-5)


def _sac_config():
    """SAC through the runner: phase A 2 arenas of 1 agent for 6 updates, phase B 2 of 2 agents."""
    return {
        "env": "reachtest-v0",
        "algorithm": "sac",
        "env_config": {"num_agents": 2, "max_steps": 4},
        "algo": {
            "num_envs": 2,
            "total_env_steps": 2 * 12,
            "buffer_size": 64,
            "batch_size": 8,
            "learning_starts": 4,
            "updates_per_step": 2,
            "hidden": "16,16",
        },
        "curriculum": {
            "window": 2,
            "stages": [
                {"name": "A", "env_config": {"num_agents": 1}, "budget": 2 * 6},
                {"name": "B"},
            ],
        },
        "run": {
            "log_every": 3,
            "eval_every": 6,
            "eval_episodes": 2,
            "checkpoint_every": 3,
            "progress": False,
        },
    }


def test_sac_runs_through_the_runner_resumes_exactly_and_keeps_its_buffer(reach_env, tmp_path):
    import stigmax
    from stigmax.algos.sac import SAC
    from stigmax.training import build, load_run, train
    from stigmax.training.runlog import MetricsLog

    straight = train(_sac_config(), out=tmp_path / "straight")
    half = train(_sac_config(), out=tmp_path / "half", max_updates=3)
    train(None, resume=half)  # switches phase at update 6, after the resume
    setup, a = load_run(straight)
    _, b = load_run(half)
    assert isinstance(setup.trainer, SAC) and setup.config["algorithm"] == "sac"
    assert [p.env.num_agents for p in setup.phases] == [1, 2]
    assert int(a.update) == int(b.update) == 12 and int(b.env_steps) == 24
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # The buffer crossed the phase switch: 6 updates x 2 arenas x 1 agent, then 6 x 2 x 2 rows.
    assert int(a.buffer.size) == 6 * 2 + 6 * 4
    # Learning needs 4 env steps done and 8 rows stored: from update 4 on (6 rows after update 3).
    assert int(a.grad_steps) == 2 * (12 - 3)
    records = MetricsLog.read(half / "metrics.jsonl")
    assert [r["phase"] for r in records] == [0, 0, 1, 1]
    assert "eval/return" in records[-1] and "critic_loss" in records[-1]
    policy = stigmax.load_policy(straight)
    obs, _ = policy.env.reset(jax.random.PRNGKey(0))
    actions, _ = policy.act(jax.random.PRNGKey(1), obs, policy.init_carry(2))
    assert actions.shape == (2, 2) and np.all(np.abs(np.asarray(actions)) <= 1.0)
    with pytest.raises(ValueError, match=r"'algorithm' = 'ppo' is not one of ddpg, mappo, sac"):
        build({**_sac_config(), "algorithm": "ppo"})
    with pytest.raises(ValueError, match=r"sac: unknown key 'epochs'"):
        build({**_sac_config(), "algo": {"epochs": 3}})
    with pytest.raises(ValueError, match="'algorithm' takes a value, not keys"):
        train(_sac_config(), {"algorithm.x": 1}, out=tmp_path / "bad")
