"""Multi-agent SAC: Polyak, the tanh-Gaussian's density, temperature tuning, the replay buffer and what
goes into it, masking, learning a continuous reach task, exact resume and config errors.

Compiles are what cost on a 2-core CPU, so one trainer (``trained``) is compiled once (init, one run
length, one learn step) and most tests read its states: its first chunk of updates is all random
actions (``learning_starts``), later ones learn.
"""

from __future__ import annotations

import math

import distrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stigmax.algos.sac import (
    LEARNER_FIELDS,
    SAC,
    ReplayBuffer,
    TanhNormal,
    log1m_tanh_sq,
    make_config,
    make_train,
    polyak,
    sac_policy,
    temperature_loss,
)
from toy_envs import CueEnv, ReachEnv, train_in_chunks

# One worker runs the module: its trainer (``trained``) is compiled and trained once.
pytestmark = pytest.mark.xdist_group("sac")

ENV = dict(num_agents=3, dead_agents=1, max_steps=20, reach_radius=0.1)
CONFIG = dict(
    num_envs=8,
    buffer_size=5_000,  # 24 rows per update: wraps after 209 updates
    batch_size=128,
    learning_starts=200,  # env steps: the whole first chunk (25 updates x 8 envs) acts randomly
    hidden="64,64",
    updates_per_step=8,
    gamma=0.9,
    actor_lr=1e-3,
    critic_lr=1e-3,
    alpha_lr=1e-3,
    init_alpha=0.1,
    critic_input="global",  # the centralised critic: the global state's bookkeeping is tested too
)
CHUNK = 25
CHUNKS = 12


@pytest.fixture(scope="module")
def trained():
    """12 chunks of 25 updates on the reach task (3 slots, slot 0 dead), every state kept."""
    env = ReachEnv(**ENV)
    return train_in_chunks(env, SAC(env, make_config(CONFIG)), CHUNKS, CHUNK)


@pytest.fixture(scope="module")
def learn_step(trained):
    return jax.jit(trained.trainer.learn_step)


def _learner(ts):
    return {f: getattr(ts, f) for f in LEARNER_FIELDS}


def _rows(ts, trainer, updates):
    """The first ``updates`` inserts of the buffer as numpy ``(T, E, N, ...)``."""
    e, n = trainer.config.num_envs, trainer.num_agents
    return {
        k: np.asarray(v[: updates * e * n]).reshape(updates, e, n, *v.shape[1:])
        for k, v in ts.buffer.data.items()
    }


def _tree_equal(a, b) -> None:
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# ------------------------------------------------------------------------------------------ pieces
def test_polyak_update_is_exact_and_tau_one_copies():
    online = {"w": jnp.array([1.0, -2.0, 3.5]), "b": {"c": jnp.array([[0.25]])}}
    target = {"w": jnp.array([0.5, 4.0, -1.0]), "b": {"c": jnp.array([[2.0]])}}
    tau = 0.005
    leaves = [jax.tree_util.tree_leaves(x) for x in (online, target)]
    for out, exact in (
        (polyak(online, target, tau), True),
        (jax.jit(polyak)(online, target, tau), False),
    ):
        for o, t, got in zip(*leaves, jax.tree_util.tree_leaves(out), strict=True):
            # The same float32 operations in numpy: bit-equal op by op; under jit XLA may fuse into
            # a multiply-add, one rounding fewer.
            o, t = np.asarray(o), np.asarray(t)
            want = np.float32(tau) * o + np.float32(1.0 - tau) * t
            if exact:
                np.testing.assert_array_equal(np.asarray(got), want)
            np.testing.assert_allclose(np.asarray(got), want, rtol=2e-7, atol=0)
    _tree_equal(polyak(online, target, 1.0), online)
    _tree_equal(polyak(online, target, 0.0), target)


def test_tanh_normal_density_matches_distrax_and_change_of_variables():
    low, high = jnp.array([-2.0, 0.0]), jnp.array([1.0, 3.0])
    # Analytic change of variables at a few points of a 1-D Box [-2, 1] (center -0.5, half 1.5).
    u = np.array([-0.9, -0.2, 0.0, 0.5, 0.99])
    m, s, half = 0.3, math.exp(-0.4), 1.5
    z = np.arctanh(u)
    dens = np.exp(-0.5 * ((z - m) / s) ** 2) / (s * math.sqrt(2 * math.pi)) / (half * (1 - u**2))
    edges = np.linspace(-2.0, 1.0, 31)
    centers = (edges[:-1] + edges[1:]) / 2

    @jax.jit
    def compute() -> dict:
        dist = TanhNormal(jnp.array([0.3, -0.8]), jnp.array([-0.4, 0.2]), low, high)
        # The reference: distrax's Gaussian through Tanh and the affine map onto the Box.
        ref = distrax.Transformed(
            distrax.MultivariateNormalDiag(dist.mean, jnp.exp(dist.log_std)),
            distrax.Block(
                distrax.Chain(
                    [
                        distrax.ScalarAffine(shift=(high + low) / 2, scale=(high - low) / 2),
                        distrax.Tanh(),
                    ]
                ),
                1,
            ),
        )
        many, many_logp = jax.vmap(dist.sample_and_log_prob)(
            jax.random.split(jax.random.PRNGKey(1), 64)
        )
        one = TanhNormal(jnp.array([m]), jnp.array([-0.4]), jnp.array([-2.0]), jnp.array([1.0]))
        far = TanhNormal(jnp.array([30.0, -40.0]), jnp.array([-5.0, -5.0]), low, high)
        return {
            "many": many,
            "many_logp": many_logp,
            "ref_logp": ref.log_prob(many),
            "inverted_logp": dist.log_prob(many),
            "points": one.log_prob(jnp.asarray(-0.5 + half * u, jnp.float32)[:, None]),
            "samples": jax.vmap(one.sample)(jax.random.split(jax.random.PRNGKey(3), 200_000)),
            "pdf": jnp.exp(one.log_prob(jnp.asarray(centers, jnp.float32)[:, None])),
            "far_logp": far.sample_and_log_prob(jax.random.PRNGKey(4))[1],
            "log1m": log1m_tanh_sq(jnp.array([0.0, 3.0, -25.0])),
        }

    out = jax.device_get(compute())
    np.testing.assert_allclose(out["many_logp"], out["ref_logp"], rtol=1e-4, atol=1e-4)
    # log_prob (inverting through atanh) agrees with the log-density the sampler returned.
    np.testing.assert_allclose(out["inverted_logp"], out["many_logp"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(out["points"], np.log(dens), rtol=1e-4, atol=2e-4)
    assert np.all(out["many"] >= [-2.0, 0.0]) and np.all(out["many"] <= [1.0, 3.0])
    # Monte Carlo: a histogram of samples follows the density.
    hist, _ = np.histogram(out["samples"][:, 0], bins=edges, density=True)
    np.testing.assert_allclose(hist, out["pdf"], atol=0.03 * out["pdf"].max())
    # Saturated pre-tanh values keep finite log-probabilities (the stable log(1 - tanh^2)).
    assert np.isfinite(out["far_logp"])
    np.testing.assert_allclose(
        out["log1m"],
        [0.0, math.log(1 - math.tanh(3.0) ** 2), 2 * (math.log(2) - 25.0)],
        rtol=1e-5,
    )


def test_actor_actions_lie_in_the_box(trained):
    # The trained actor's parameters, with the squashing rescaled onto an asymmetric Box.
    actor = trained.trainer.actor.clone(low=(-2.0, 0.0), high=(1.0, 3.0))
    params = trained.states[-1].actor_params
    obs = 10.0 * jax.random.normal(jax.random.PRNGKey(0), (512, 3))

    @jax.jit
    def compute() -> tuple:
        dist = actor.apply(params, obs, method="dist")
        # The stepped form (what policies call) has an empty carry and the same distribution.
        carry, stepped = actor.apply(
            params, actor.initialize_carry(512), obs, jnp.zeros(512, bool), method="step"
        )
        return dist.log_std, dist.sample(jax.random.PRNGKey(2)), dist.mode(), carry, stepped.mode()

    log_std, sample, mode, carry, stepped_mode = jax.device_get(compute())
    assert log_std.min() >= -5.0 and log_std.max() <= 2.0
    for a in (sample, mode):
        assert a.shape == (512, 2)
        assert np.all(a >= [-2.0, 0.0]) and np.all(a <= [1.0, 3.0])
        assert a[:, 0].max() - a[:, 0].min() > 1.0  # spread over the Box, not stuck in [-1, 1]
    assert carry.shape == (512, 0)
    np.testing.assert_array_equal(stepped_mode, mode)


def test_replay_buffer_wraps_around_and_samples_only_filled_rows():
    buf = ReplayBuffer.create(5, {"x": jnp.zeros(()), "v": jnp.zeros((2,))})
    buf = buf.add({"x": jnp.array([1.0, 2.0, 3.0]), "v": jnp.ones((3, 2))})
    assert int(buf.size) == 3 and int(buf.ptr) == 3
    drawn = np.asarray(buf.sample(jax.random.PRNGKey(0), 2000)["x"])
    assert set(np.unique(drawn)) == {1.0, 2.0, 3.0}  # never an unfilled (zero) row
    buf = buf.add({"x": jnp.array([4.0, 5.0, 6.0]), "v": jnp.ones((3, 2))})
    # Row 0 (the oldest, x = 1) was overwritten by x = 6; the pointer wrapped to 1.
    np.testing.assert_array_equal(buf.data["x"], [6.0, 2.0, 3.0, 4.0, 5.0])
    assert int(buf.size) == 5 and int(buf.ptr) == 1
    drawn = np.asarray(buf.sample(jax.random.PRNGKey(1), 5000)["x"])
    assert set(np.unique(drawn)) == {2.0, 3.0, 4.0, 5.0, 6.0}
    counts = np.bincount(drawn.astype(int), minlength=7)[2:]
    assert counts.min() > 850  # uniform: 1000 expected each
    with pytest.raises(ValueError, match="exceeds the capacity 5"):
        buf.add({"x": jnp.zeros(6), "v": jnp.zeros((6, 2))})


def test_temperature_loss_gradient_direction():
    mask = jnp.array([True, True, False])
    grad = jax.grad(temperature_loss)
    # Entropy -mean(log p) over the two live rows: 3 (above the target -2) -> log alpha goes down.
    assert float(grad(jnp.float32(0.0), jnp.array([-3.0, -3.0, 50.0]), mask, -2.0)) > 0
    # Entropy -5 (below the target) -> log alpha goes up; the masked row (log p = -50) is ignored.
    assert float(grad(jnp.float32(0.0), jnp.array([5.0, 5.0, -50.0]), mask, -2.0)) < 0


# ------------------------------------------------------------------------------------------ stored transitions
def test_transitions_store_final_observations_terminations_and_masks(trained):
    """The random first chunk: next_obs is the observation before the auto-reset, only terminations
    are terminal, dead agents' rows are masked."""
    trainer = trained.trainer
    rows = _rows(trained.states[1], trainer, CHUNK)  # (T, E, N, ...)
    obs, nxt, done, mask = rows["obs"], rows["next_obs"], rows["done"], rows["mask"]
    assert int(trained.states[1].buffer.size) == CHUNK * 8 * 3
    # Slot 0 is dead from the start: masked and unrewarded.
    assert not mask[:, :, 0].any() and np.all(rows["reward"][:, :, 0] == 0.0)
    assert mask[0, :, 1:].all()
    # An env's elapsed time is its live agents' time feature (dead agents observe zeros); step t + 1
    # starts a new episode where it is 0.
    time = obs[..., 2].max(axis=2)  # (T, E)
    reset = np.broadcast_to((time[1:] == 0.0)[:, :, None], mask[:-1].shape)  # (T-1, E, N)
    # Within an episode the stored next observation is the next step's observation.
    np.testing.assert_array_equal(nxt[:-1][~reset], obs[1:][~reset])
    # Where the episode ended it is the final observation, one step on, not the next episode's first.
    live_end = reset & mask[:-1] & (done[:-1] == 0.0)
    assert live_end.sum() >= 8  # every env's first episode ended within the chunk
    np.testing.assert_allclose(
        nxt[:-1, ..., 2][live_end], obs[:-1, ..., 2][live_end] + 0.05, atol=1e-6
    )
    assert np.all(obs[1:, ..., 2][live_end] == 0.0)
    assert not np.allclose(nxt[:-1][live_end], obs[1:][live_end])
    # The centralised critic's global state follows the same rules (it starts with the own obs).
    state, next_state = rows["state"], rows["next_state"]
    np.testing.assert_array_equal(state[..., :3][mask], obs[mask])
    np.testing.assert_array_equal(next_state[:-1][~reset], state[1:][~reset])
    np.testing.assert_array_equal(next_state[:-1, ..., :3][live_end], nxt[:-1][live_end])
    assert np.all(state[1:, ..., 2][live_end] == 0.0)
    # Time-limit truncations (final time feature 1.0) are not terminal: they bootstrap.
    trunc = mask & np.isclose(nxt[..., 2], 1.0)
    assert trunc.sum() > 0 and np.all(done[trunc] == 0.0)
    # Reaching the target terminates the agent: done, and the agent is masked from then on.
    term = mask & (done == 1.0)
    assert term.sum() > 0, "no agent reached its target in the random chunk"
    assert np.all(-rows["reward"][term] < 0.1)  # within reach_radius of the target
    t, e, i = np.nonzero(term[:-1])
    same_episode = ~reset[t, e, i]
    assert np.all(~mask[t + 1, e, i][same_episode])
    # The random chunk really was random: uniform over the Box, and no gradient step yet.
    assert np.all(trained.metrics[0]["learning"] == 0.0)
    assert np.abs(rows["action"][mask].mean(0)).max() < 0.1
    assert np.all(np.abs(rows["action"]) <= 1.0)


# ------------------------------------------------------------------------------------------ learn step
def _batch(ts, key, size=128):
    return ts.buffer.sample(key, size)


def test_masked_rows_are_excluded_from_the_losses(trained, learn_step):
    ts = trained.states[2]
    batch = _batch(ts, jax.random.PRNGKey(0))
    mask = np.asarray(batch["mask"])
    assert 0 < mask.sum() < mask.size  # the dead slot's rows are in the sample
    # Other (finite, large) values in the masked rows of every field but the mask itself.
    live = batch["mask"]
    garbage = {
        k: v if k == "mask" else jnp.where(live.reshape((-1,) + (1,) * (v.ndim - 1)), v, 1e3)
        for k, v in batch.items()
    }
    key = jax.random.PRNGKey(1)
    out_a, info_a = learn_step(_learner(ts), batch, key)
    out_b, info_b = learn_step(_learner(ts), garbage, key)
    leaves_a = jax.tree_util.tree_leaves((out_a, info_a))
    leaves_b = jax.tree_util.tree_leaves((out_b, info_b))
    for a, b in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    # The critic loss over the batch is the plain loss over its live rows (masked means, not sums).
    loss = jax.jit(trained.trainer.critic_loss)
    target = jax.random.normal(jax.random.PRNGKey(4), mask.shape)
    live_rows = {k: v[mask] for k, v in batch.items()}
    full, _ = loss(ts.critic_params, batch, target)
    only, _ = loss(ts.critic_params, live_rows, target[mask])
    np.testing.assert_allclose(float(full), float(only), rtol=1e-5)


def _hold_entropy(actor_params, log_std_raw: float):
    """Actor params whose distribution is N(0, e^{2 log_std}) before tanh for every observation:
    zero head kernels, zero mean bias, a log-std bias that the soft clip maps to the wanted log-std
    (and, at +-10, with a vanishing gradient)."""
    p = jax.tree_util.tree_map(jnp.asarray, actor_params)
    heads = dict(p["params"])
    heads["mean_head"] = jax.tree_util.tree_map(jnp.zeros_like, heads["mean_head"])
    heads["log_std_head"] = {
        "kernel": jnp.zeros_like(heads["log_std_head"]["kernel"]),
        "bias": jnp.full_like(heads["log_std_head"]["bias"], log_std_raw),
    }
    return {"params": heads}


def test_temperature_follows_the_policy_entropy(trained, learn_step):
    ts = trained.states[2]
    batch = _batch(ts, jax.random.PRNGKey(2))
    target = trained.trainer.target_entropy
    assert target == -2.0  # -action_dim
    # raw 0.458 -> log-std 0 (std 1: near the squashed maximum, about +1.3 nats over 2 dims);
    # raw -10 -> log-std -5 (about -7.2 nats).
    for raw, direction in ((0.458, -1.0), (-10.0, 1.0)):
        # A fresh Adam state, so the step follows this batch's gradient, not earlier momentum.
        learner = _learner(ts) | {
            "actor_params": _hold_entropy(ts.actor_params, raw),
            "alpha_opt": trained.trainer.alpha_tx.init(ts.log_alpha),
        }
        new, info = learn_step(learner, batch, jax.random.PRNGKey(3))
        entropy = float(info["entropy"])
        assert (entropy > target) == (direction < 0), entropy
        moved = float(new["log_alpha"]) - float(ts.log_alpha)
        assert moved * direction > 0, (raw, moved)


def test_a_fixed_alpha_stays(trained):
    ts = trained.states[2]
    fixed = SAC(trained.env, make_config({**CONFIG, "autotune_alpha": False}))
    batch = _batch(ts, jax.random.PRNGKey(2))
    new, info = jax.jit(fixed.learn_step)(_learner(ts), batch, jax.random.PRNGKey(3))
    assert float(new["log_alpha"]) == float(ts.log_alpha)
    np.testing.assert_allclose(float(info["alpha"]), math.exp(float(ts.log_alpha)), rtol=1e-6)
    for name in ("critic_params", "actor_params"):  # while the networks did learn
        assert not np.allclose(
            np.asarray(jax.tree_util.tree_leaves(new[name])[0]),
            np.asarray(jax.tree_util.tree_leaves(getattr(ts, name))[0]),
        )


# ------------------------------------------------------------------------------------------ learning
def _oracle_and_random_returns(episodes: int = 20_000) -> tuple[float, float]:
    """Mean episode return (summed over the 2 live agents) of the optimal greedy-per-axis policy
    and of uniform random actions on the reach task, simulated in numpy."""
    out = []
    for greedy in (True, False):
        rng = np.random.default_rng(0)
        pos = rng.uniform(-1, 1, (episodes, 2, 2))
        tgt = rng.uniform(-1, 1, (episodes, 2, 2))
        alive = np.ones((episodes, 2), bool)
        ret = np.zeros(episodes)
        for _ in range(ENV["max_steps"]):
            a = np.clip((tgt - pos) / 0.2, -1, 1) if greedy else rng.uniform(-1, 1, pos.shape)
            pos = np.where(alive[..., None], np.clip(pos + 0.2 * a, -1, 1), pos)
            d = np.linalg.norm(tgt - pos, axis=-1)
            ret += np.where(alive, -d, 0.0).sum(1)
            alive &= d >= ENV["reach_radius"]
        out.append(float(ret.mean()))
    return out[0], out[1]


def test_sac_learns_the_reach_task(trained):
    """300 updates (2,400 environment steps, 2,200 gradient steps): the greedy policy, run through
    the Policy interface by the evaluation code, gets close to the optimum, far from random.
    A Q target without the reward, or an actor without the critic's gradient, stays near random."""
    from stigmax.evaluation.rollout import evaluate

    oracle, random_return = _oracle_and_random_returns()
    assert oracle > -5.0 and random_return < -40.0
    random_phase = trained.metrics[0]["episode/return"]
    np.testing.assert_allclose(np.nanmean(random_phase), random_return, rtol=0.25)
    # Rebuilt from the config and the parameters alone, as evaluation code would.
    policy = sac_policy(trained.env, trained.states[-1].actor_params, CONFIG)
    scores = evaluate(trained.env, policy, jax.random.PRNGKey(7), 256)
    greedy = float(np.mean(scores["return"]))
    assert greedy > oracle - 1.5, (greedy, oracle)
    # The stochastic policy of the last chunk is close too (the temperature fell from 0.1).
    late = np.nanmean(np.concatenate([m["episode/return"] for m in trained.metrics[-3:]]))
    assert late > oracle - 3.0, late
    assert float(trained.metrics[-1]["alpha"][-1]) < 0.1
    # 300 updates x 24 rows wrapped the 5,000-row buffer.
    final = trained.states[-1]
    assert int(final.buffer.size) == 5_000 and int(final.buffer.ptr) == (300 * 24) % 5_000
    assert int(final.grad_steps) == (300 - 25) * 8 and int(final.env_steps) == 2400


# ------------------------------------------------------------------------------------------ resume
def test_resume_from_a_checkpoint_continues_exactly(trained, tmp_path):
    """N = 50 updates in one scan from state k equal K = 25 updates, a checkpoint save and restore,
    then N - K = 25 more."""
    from stigmax.training.checkpoint import Checkpointer

    k = 3
    with Checkpointer(tmp_path / "ckpt") as ckpt:
        ckpt.save(int(trained.states[k + 1].update), trained.states[k + 1], {"phase": 0})
        template = jax.eval_shape(trained.trainer.init, jax.random.PRNGKey(0))
        restored, _ = ckpt.restore(template)
    _tree_equal(restored, trained.states[k + 1])
    # Restored arrays are committed to their device, jit outputs are not: a different jit cache key.
    # Going through numpy reuses the compiled chunk (same program, same numbers) instead of compiling
    # it again.
    restored = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)), restored)
    resumed, metrics = trained.run(restored, CHUNK)
    # Bit-identical to the uninterrupted run: everything training reads is in the TrainState.
    _tree_equal(resumed, trained.states[k + 2])
    _tree_equal(metrics, trained.metrics[k + 1])
    # And to one scan over all 50 updates: another program, bit-identical on this CPU; allclose in
    # case a backend fuses it differently.
    straight, _ = jax.jit(trained.trainer.run, static_argnums=1)(trained.states[k], 2 * CHUNK)
    for a, b in zip(
        jax.tree_util.tree_leaves(straight), jax.tree_util.tree_leaves(resumed), strict=True
    ):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)


# ------------------------------------------------------------------------------------------ config
def test_config_errors_name_the_field_and_what_is_allowed(tmp_path):
    with pytest.raises(ValueError, match=r"sac: unknown key 'tua'.*Did you mean 'tau'"):
        make_config({"tua": 0.1})
    with pytest.raises(
        ValueError, match=r"sac: 'tau' = 2\.0 is out of range; allowed: 0\.0 <= value <= 1\.0"
    ):
        make_config({"tau": 2.0})
    with pytest.raises(ValueError, match=r"'critic_input' = 'central'.*one of 'local', 'global'"):
        make_config({"critic_input": "central"})
    with pytest.raises(ValueError, match=r"sac: 'hidden' = '256,x' is not allowed"):
        make_config({"hidden": "256,x"})
    with pytest.raises(ValueError, match=r"'log_std_min' = 2\.0 must be below 'log_std_max'"):
        make_config({"log_std_min": 2.0})
    with pytest.raises(ValueError, match=r"'batch_size' = 512 must not exceed 'buffer_size' = 100"):
        make_config({"batch_size": 512, "buffer_size": 100})
    assert make_config({"hidden": [32, 16]}).hidden_sizes == (32, 16)
    cfg = make_config()
    assert (cfg.batch_size, cfg.buffer_size, cfg.tau, cfg.gamma) == (256, 100_000, 0.005, 0.99)
    assert (cfg.actor_lr, cfg.critic_lr, cfg.init_alpha, cfg.hidden_sizes) == (
        3e-4,
        3e-4,
        0.01,
        (256, 128, 64),
    )
    with pytest.raises(ValueError, match="needs a 1-D Box action space; cuetest-v0 has Discrete"):
        SAC(CueEnv(), cfg)
    with pytest.raises(ValueError, match=r"'buffer_size' = 10 must hold one step of every env"):
        SAC(ReachEnv(), make_config({"buffer_size": 10, "batch_size": 4}))
    # A local critic's state has no global-state leaves (orbax cannot save zero-size arrays), so it
    # checkpoints; built from its shapes, without compiling init.
    from stigmax.training.checkpoint import Checkpointer

    local = SAC(ReachEnv(), make_config({"num_envs": 2, "buffer_size": 64, "batch_size": 8}))
    shapes = jax.eval_shape(local.init, jax.random.PRNGKey(0))
    assert shapes.runner.state is None and "state" not in shapes.buffer.data
    zeros = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    with Checkpointer(tmp_path / "local") as ckpt:
        ckpt.save(0, zeros, {})
        _tree_equal(ckpt.restore(shapes)[0], zeros)
    with pytest.raises(ValueError, match="make_train needs an env with a Box action space"):
        make_train({})
    train = make_train({"num_envs": 4, "total_env_steps": 100}, ReachEnv())
    assert train.trainer.num_updates == 25 and train.trainer.steps_per_update == 4
    # updates_per_step 0 follows the document's ratio: one gradient step per 10 agent transitions.
    assert SAC(ReachEnv(num_agents=16), make_config({"num_envs": 64})).updates_per_step == 102
