"""The graph encoder over the delivered communication graph (``encoder='gcn'``): equivariance,
decentralization (only delivered messages reach an agent), swarm separation, errors, and MAPPO with
swarm-preserving minibatches on the toy relay task."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stigmax.algos.mappo import MAPPO, default_networks, make_config, swarm_minibatch_indices
from stigmax.nets import FeedForwardActor, GraphEncoder
from stigmax.policies.learned import LearnedPolicy
from toy_envs import RELAY_MAPPO, CueEnv, RelayEnv

LOCAL, MSG, N, H = 3, 2, 5, 8
F = LOCAL + MSG + 3 * N
R0 = LOCAL + MSG  # first column of the received block
Q0, P0 = R0 + N, R0 + 2 * N  # link quality, proximity


def _rows(key, received: np.ndarray, swarms: int = 1) -> np.ndarray:
    """Random rows ``(swarms * N, F)`` with the given ``received (N, N)`` in every swarm."""
    x = np.array(jax.random.uniform(key, (swarms * N, F), jnp.float32))
    for g in range(swarms):
        x[g * N : (g + 1) * N, R0:Q0] = received
    return x


# A chain 3 -> 2 -> 1 -> 0 (received[i, j]: i got j's message) plus 0 -> 4.
CHAIN = np.zeros((N, N), np.float32)
CHAIN[0, 1] = CHAIN[1, 2] = CHAIN[2, 3] = CHAIN[4, 0] = 1.0


@pytest.fixture(scope="module")
def encoder():
    enc = GraphEncoder((LOCAL, MSG, N), hidden=H, layers=2, kernel_init="uniform")
    x = _rows(jax.random.PRNGKey(0), CHAIN)
    params = enc.init(jax.random.PRNGKey(1), jnp.asarray(x))
    apply = jax.jit(lambda x: enc.apply(params, x))
    return enc, params, apply


def test_gcn_permutation_equivariance(encoder):
    _, _, apply = encoder
    rng = np.random.default_rng(0)
    received = (rng.random((N, N)) < 0.5).astype(np.float32)
    np.fill_diagonal(received, 0.0)
    x = _rows(jax.random.PRNGKey(2), received)
    perm = rng.permutation(N)
    px = x[perm].copy()  # row k of the permuted swarm is agent perm[k]
    for start in (R0, Q0, P0):  # and its per-neighbour columns follow the same relabelling
        px[:, start : start + N] = x[perm][:, start + perm]
    out, pout = np.asarray(apply(jnp.asarray(x))), np.asarray(apply(jnp.asarray(px)))
    assert out.shape == (N, H)
    np.testing.assert_allclose(pout, out[perm], atol=1e-5)


def test_gcn_reads_only_delivered_messages(encoder):
    """With 2 rounds on the chain 3 -> 2 -> 1 -> 0, agent 0 hears 1 and (2 hops) 2, never 3 or 4."""
    _, _, apply = encoder
    x = _rows(jax.random.PRNGKey(3), CHAIN)
    base = np.asarray(apply(jnp.asarray(x)))

    def out_after(edit) -> np.ndarray:
        y = x.copy()
        edit(y)
        return np.asarray(apply(jnp.asarray(y)))

    def poke(j, lo, hi):
        def edit(y):
            y[j, lo:hi] += 0.7

        return edit

    # Agent 3 is 3 delivered hops from 0, agent 4 none (0 -> 4 only): their local and msg blocks
    # do not reach agent 0.
    for j in (3, 4):
        np.testing.assert_array_equal(out_after(poke(j, 0, R0))[0], base[0])
    # A delivered neighbour's msg reaches it (round 1), and its 2-hop one (round 2).
    assert not np.allclose(out_after(poke(1, LOCAL, R0))[0], base[0], atol=1e-4)
    assert not np.allclose(out_after(poke(2, LOCAL, R0))[0], base[0], atol=1e-4)
    # Link quality of a delivered edge gates it; of an undelivered edge it changes nothing at all.
    assert not np.allclose(out_after(poke(0, Q0 + 1, Q0 + 2))[0], base[0], atol=1e-4)

    def undelivered_edges(y):
        y[:, Q0:] = np.where(np.tile(CHAIN, 2) > 0, y[:, Q0:], 0.3)

    np.testing.assert_array_equal(out_after(undelivered_edges), base)

    # Cutting the only link 1 -> 0 removes everything but agent 0's own row from its output.
    cut = x.copy()
    cut[0, R0 + 1] = 0.0
    alone = np.asarray(apply(jnp.asarray(cut)))[0]
    others = cut.copy()
    others[1:, :R0] += 0.7  # every other agent's local and msg blocks
    np.testing.assert_array_equal(np.asarray(apply(jnp.asarray(others)))[0], alone)
    assert not np.allclose(alone, base[0], atol=1e-4)


def test_gcn_swarms_in_one_batch_are_independent(encoder):
    _, _, apply = encoder
    x = _rows(jax.random.PRNGKey(4), CHAIN, swarms=2)
    both = np.asarray(apply(jnp.asarray(x)))
    np.testing.assert_allclose(both[:N], np.asarray(apply(jnp.asarray(x[:N]))), atol=1e-6)
    y = x.copy()
    y[N:, :R0] += 1.0  # swarm 1's local and msg blocks
    y[N:, R0:Q0] = 1.0 - np.eye(N)  # and a fully connected graph
    changed = np.asarray(apply(jnp.asarray(y)))
    np.testing.assert_array_equal(changed[:N], both[:N])
    assert not np.allclose(changed[N:], both[N:], atol=1e-4)
    # Leading axes: (T, B, F) is the same as each (B, F) on its own.
    seq = jnp.stack([jnp.asarray(x), jnp.asarray(y)])
    np.testing.assert_allclose(
        np.asarray(apply(seq)), np.stack([both, changed]), rtol=1e-5, atol=1e-6
    )


def test_gcn_errors(encoder):
    enc, params, _ = encoder
    with pytest.raises(ValueError, match=r"has 19 features but graph_layout .*num_agents >= 1"):
        enc.apply(params, jnp.zeros((N, F - 1)))
    # Another swarm size is read from the width: the same weights run on N + 1 agents.
    bigger = enc.apply(params, jnp.zeros((N + 1, F + 3)))
    assert bigger.shape == (N + 1, enc.hidden)
    with pytest.raises(
        ValueError, match=r"7 rows \(axis -2\) are not a multiple of num_agents = 5"
    ):
        enc.apply(params, jnp.zeros((7, F)))
    key, carry, resets = jax.random.PRNGKey(0), jnp.zeros((N, 0)), jnp.zeros((1, N), bool)
    with pytest.raises(ValueError, match=r"Trunk: 'graph_layout' = \(\) must be"):
        FeedForwardActor((2,), encoder="gcn").init(key, carry, jnp.zeros((1, N, F)), resets)


def test_gcn_actor_step_matches_sequence_and_acts_as_learned_policy():
    env = RelayEnv(num_agents=3)
    f = env.observation_space().shape[0]
    layout = env.graph_layout
    actor = FeedForwardActor((2,), hidden=H, mlp_layers=1, encoder="gcn", graph_layout=layout)
    obs = jax.random.uniform(jax.random.PRNGKey(5), (3, 6, f))  # (T, 2 swarms of 3, F)
    resets = jnp.zeros((3, 6), bool)
    carry = actor.initialize_carry(6)
    params = jax.jit(actor.init)(jax.random.PRNGKey(6), carry, obs, resets)
    assert set(params["params"]["trunk"]["torso"]) >= {"embed_local", "embed_msg", "gate_0"}
    _, dist = jax.jit(actor.apply)(params, carry, obs, resets)
    step = jax.jit(lambda o, r: actor.apply(params, carry, o, r, method="step")[1].logits)
    for t in range(3):
        np.testing.assert_allclose(step(obs[t], resets[t]), dist.logits[t], atol=1e-5)
    # LearnedPolicy acts on one env's (N, F) observation: one swarm.
    policy = LearnedPolicy(env, actor, params)
    env_obs, _ = jax.jit(env.reset)(jax.random.PRNGKey(7))
    actions, new_carry = jax.jit(policy.act)(jax.random.PRNGKey(8), env_obs, policy.init_carry(3))
    assert actions.shape == (3,) and new_carry.shape == (3, 0)


# ------------------------------------------------------------------------------------------ mappo
def test_swarm_minibatch_indices_keep_swarms_whole():
    idx = np.asarray(swarm_minibatch_indices(jax.random.PRNGKey(0), 24, 3, 4))  # 8 swarms, 4 mbs
    assert idx.shape == (4, 6)
    np.testing.assert_array_equal(np.sort(idx.reshape(-1)), np.arange(24))
    blocks = idx.reshape(-1, 3)
    assert np.all(blocks[:, 0] % 3 == 0) and np.all(np.diff(blocks, axis=1) == 1)
    assert not np.array_equal(idx.reshape(-1), np.arange(24))  # shuffled
    plain = swarm_minibatch_indices(jax.random.PRNGKey(1), 12, 1, 3)
    np.testing.assert_array_equal(
        plain.reshape(-1), jax.random.permutation(jax.random.PRNGKey(1), 12)
    )
    with pytest.raises(ValueError, match=r"8 swarm groups .* do not split into 3 minibatches"):
        swarm_minibatch_indices(jax.random.PRNGKey(0), 24, 3, 3)


def test_mappo_gcn_networks_and_config_errors():
    env = RelayEnv(num_agents=3)
    actor, critic = default_networks(env, make_config({"encoder": "gcn"}))
    assert actor.encoder == "gcn" and tuple(actor.graph_layout) == (2, 1, 3)
    assert critic.encoder == "mlp"  # the centralized critic reads the global state
    _, local = default_networks(env, make_config({"encoder": "gcn", "critic": "local"}))
    assert local.encoder == "gcn" and tuple(local.graph_layout) == (2, 1, 3)
    with pytest.raises(ValueError, match=r"needs env\.graph_layout .*cuetest-v0"):
        default_networks(CueEnv(), make_config({"encoder": "gcn"}))
    # 2 envs x 1 chunk = 2 swarms: 6 columns split into 3 minibatches, but not 2 swarms.
    cfg = make_config(
        dict(encoder="gcn", num_envs=2, rollout_len=4, chunk_len=4, num_minibatches=3)
    )
    with pytest.raises(ValueError, match="'num_minibatches' = 3 must divide the 2 swarm chunks"):
        MAPPO(env, cfg)
    MAPPO(env, make_config({**cfg.__dict__, "encoder": "mlp"}))  # fine without a graph encoder


def _relay_hits(encoder: str) -> tuple[float, float]:
    env = RelayEnv(num_agents=3, max_steps=4)
    trainer = MAPPO(env, make_config({**RELAY_MAPPO, "encoder": encoder}))
    _ts, metrics = jax.jit(lambda k: trainer.run(trainer.init(k), trainer.num_updates))(
        jax.random.PRNGKey(0)
    )
    for name, value in metrics.items():
        assert np.all(np.isfinite(np.asarray(value))) or name.startswith("episode/"), name
    hits = np.asarray(metrics["episode/hits"]) / 12.0  # 3 agents x 4 steps
    return float(np.nanmean(hits[0])), float(np.nanmean(hits[-3:]))  # update 0: the initial policy


def test_mappo_gcn_learns_the_relay_task_an_mlp_cannot():
    """The target bit reaches an agent only as a neighbour's delivered message: MAPPO with the graph
    encoder (actor and local critic, swarm minibatches) learns it, an MLP on the row stays at chance."""
    early, late = _relay_hits("gcn")
    assert early < 0.65 and late > 0.9, (early, late)  # chance is 0.5
    _, mlp_late = _relay_hits("mlp")
    assert mlp_late < 0.62, mlp_late


def test_a_gcn_policy_reads_other_swarm_sizes_an_mlp_does_not() -> None:
    """observation_width_for: a graph-encoder actor trained on N agents acts on an env with
    another N (same local and message widths); an MLP trained on the full rows is refused."""
    import stigmax
    from stigmax.policies.learned import observation_width_for

    small = stigmax.make("urban-v0", num_agents=4)
    big = stigmax.make("urban-v0", num_agents=6)
    trained = int(small.observation_space().shape[-1])
    gcn = FeedForwardActor((5,), encoder="gcn", graph_layout=small.graph_layout)
    assert observation_width_for(big, trained, "gcn", gcn) is None
    mlp = FeedForwardActor((5,))
    with pytest.raises(ValueError, match="expects observations of"):
        observation_width_for(big, trained, "mlp", mlp)
    # The local block is still served as a prefix to a policy trained without the graph block.
    assert observation_width_for(big, small.local_dim, "local", mlp) == small.local_dim
