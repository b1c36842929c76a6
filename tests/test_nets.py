"""Network blocks: init, the GRU reset convention, scanned vs stepped, MultiDiscrete heads, masking,
the diagonal Gaussian head of continuous actors."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stigmax
from stigmax.algos.mappo import MAPPO, UPDATE_METRICS, default_networks, make_config
from stigmax.nets import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    MLP,
    Actor,
    CategoricalHead,
    ConvEncoder,
    DiagGaussian,
    FeedForwardActor,
    FeedForwardCritic,
    GaussianHead,
    MultiCategorical,
    RecurrentActor,
    RecurrentCritic,
    ResetGRU,
    ValueHead,
)
from toy_envs import CueEnv

T, B, F, H = 5, 3, 4, 8
NVEC = (3, 2, 4)


def _gram(w) -> np.ndarray:
    w = np.asarray(w)
    return w.T @ w


# ------------------------------------------------------------------------------------------ init
def test_orthogonal_init_gains_and_zero_bias():
    mlp = MLP((H, H), input_norm=True)
    mlp_params = mlp.init(jax.random.PRNGKey(0), jnp.zeros((1, H)))["params"]
    assert set(mlp_params) == {"input_norm", "dense_0", "norm_0", "dense_1", "norm_1"}
    for name in ("dense_0", "dense_1"):  # square (H, H): W^T W = 2 I for the ReLU gain
        np.testing.assert_allclose(_gram(mlp_params[name]["kernel"]), 2.0 * np.eye(H), atol=1e-5)
        assert np.all(np.asarray(mlp_params[name]["bias"]) == 0.0)

    head = CategoricalHead(NVEC).init(jax.random.PRNGKey(1), jnp.zeros((1, H)))["params"]
    kernel = np.asarray(head["Dense_0"]["kernel"])  # (8, 9), wider than tall: orthonormal rows
    np.testing.assert_allclose(kernel @ kernel.T, 1e-4 * np.eye(H), atol=1e-9)

    value = ValueHead().init(jax.random.PRNGKey(2), jnp.zeros((1, H)))["params"]
    np.testing.assert_allclose(_gram(value["Dense_0"]["kernel"]), [[1.0]], atol=1e-5)

    gru = ResetGRU(H).init(
        jax.random.PRNGKey(3), jnp.zeros((B, H)), jnp.zeros((T, B, H)), jnp.zeros((T, B), bool)
    )["params"]
    cell = gru["cell"]["gru"]
    for gate in ("hr", "hz", "hn", "ir", "iz", "in"):  # recurrent and input weights, gain 1
        np.testing.assert_allclose(_gram(cell[gate]["kernel"]), np.eye(H), atol=1e-5)
    assert "norm" in gru  # LayerNorm on the GRU output


def test_unknown_activation_is_rejected_with_the_allowed_names():
    with pytest.raises(ValueError, match="allowed: elu, gelu, relu, tanh"):
        MLP((4,), activation="swish").init(jax.random.PRNGKey(0), jnp.zeros((1, 2)))


# ------------------------------------------------------------------------------------------ GRU
@pytest.fixture(scope="module")
def gru_setup():
    gru = ResetGRU(H)
    kx, kc, kp = jax.random.split(jax.random.PRNGKey(4), 3)
    xs = jax.random.normal(kx, (T, B, F))
    carry = jax.random.normal(kc, (B, H))
    resets = jnp.zeros((T, B), bool).at[2, 0].set(True).at[0, 2].set(True)
    params = gru.init(kp, carry, xs, resets)
    return gru, params, xs, carry, resets, jax.jit(gru.apply)


def test_reset_at_t_makes_output_independent_of_the_past(gru_setup):
    _, params, xs, carry, resets, apply = gru_setup
    _, ys = apply(params, carry, xs, resets)
    xs2 = xs.at[:2].add(3.0)  # change everything before t = 2 ...
    carry2 = carry + 1.0  # ... including the initial carry
    _, ys2 = apply(params, carry2, xs2, resets)
    # Column 0 resets at t = 2: its outputs from t = 2 on are untouched; before, they moved.
    np.testing.assert_array_equal(ys2[2:, 0], ys[2:, 0])
    assert not np.allclose(ys2[:2, 0], ys[:2, 0])
    # Column 2 resets at t = 0: the initial carry is ignored entirely, but the inputs still count.
    _, ys3 = apply(params, carry2, xs, resets)
    np.testing.assert_array_equal(ys3[:, 2], ys[:, 2])
    # Column 1 never resets, so the past reaches every step.
    assert not np.allclose(ys2[2:, 1], ys[2:, 1])
    # The reset is applied *before* step t reads xs[t]: output at t = 2 equals a fresh start from zeros.
    _, y_fresh = apply(params, jnp.zeros((B, H)), xs[2:3], jnp.zeros((1, B), bool))
    np.testing.assert_allclose(ys[2, 0], y_fresh[0, 0], atol=1e-6)


def test_scanned_equals_stepped(gru_setup):
    gru, params, xs, carry, resets, apply = gru_setup
    final, ys = apply(params, carry, xs, resets)
    step = jax.jit(lambda p, c, x, r: gru.apply(p, c, x, r, method="step"))
    c = carry
    for t in range(T):
        c, y = step(params, c, xs[t], resets[t])
        np.testing.assert_allclose(y, ys[t], atol=1e-6)
    np.testing.assert_allclose(c, final, atol=1e-6)
    assert ResetGRU.initialize_carry(B, H).shape == (B, H)


# ------------------------------------------------------------------------------------------ heads
def _np_log_softmax(z):
    z = z - z.max()
    return z - np.log(np.exp(z).sum())


def test_multidiscrete_log_prob_entropy_mode_against_numpy():
    head = CategoricalHead(NVEC)
    x = jax.random.normal(jax.random.PRNGKey(5), (B, H)) * 30.0  # large so logits are not ~uniform
    params = head.init(jax.random.PRNGKey(6), x)
    dist = head.apply(params, x)
    assert dist.logits.shape == (B, len(NVEC), max(NVEC))
    flat = np.asarray(x @ params["params"]["Dense_0"]["kernel"])  # bias is zero
    actions = np.array([[0, 1, 3], [2, 0, 0], [1, 1, 2]])
    splits = np.split(flat, np.cumsum(NVEC)[:-1], axis=-1)
    for b in range(B):
        logps = [_np_log_softmax(s[b]) for s in splits]
        ref_lp = sum(lp[a] for lp, a in zip(logps, actions[b], strict=True))
        ref_ent = sum(-(np.exp(lp) * lp).sum() for lp in logps)
        np.testing.assert_allclose(dist.log_prob(jnp.asarray(actions))[b], ref_lp, rtol=1e-5)
        np.testing.assert_allclose(dist.entropy()[b], ref_ent, rtol=1e-5)
        np.testing.assert_array_equal(dist.mode()[b], [int(np.argmax(lp)) for lp in logps])


def test_sampling_frequencies_and_no_padding():
    logits = jnp.log(jnp.array([0.2, 0.5, 0.3, 0.0]) + 1e-30)  # a 3-way sub-action padded to 4
    dist = MultiCategorical(logits=jnp.broadcast_to(logits, (4000, 1, 4)))
    samples = np.asarray(dist.sample(jax.random.PRNGKey(7)))[:, 0]
    assert samples.dtype == np.int32 and samples.max() <= 2
    np.testing.assert_allclose(np.bincount(samples, minlength=3) / 4000, [0.2, 0.5, 0.3], atol=0.03)


def test_invalid_action_mask():
    head = CategoricalHead(NVEC)
    x = jax.random.normal(jax.random.PRNGKey(8), (B, H))
    params = head.init(jax.random.PRNGKey(9), x)
    mask = np.ones((B, sum(NVEC)), bool)
    mask[:, 1] = False  # sub-action 0, choice 1
    mask[0, 5:8] = False  # row 0, sub-action 2: only choice 3 left
    apply = jax.jit(head.apply)
    dist = apply(params, x, jnp.asarray(mask))
    probs = np.exp(np.asarray(dist.log_probs))
    assert np.all(probs[:, 0, 1] == 0.0) and np.all(probs[0, 2, :3] == 0.0)
    np.testing.assert_allclose(probs[0, 2, 3], 1.0, rtol=1e-6)
    np.testing.assert_allclose(probs.sum(-1), 1.0, rtol=1e-6)  # padding holds no mass
    # The valid choices keep their relative odds.
    unmasked = apply(params, x)
    p_ref = np.exp(np.asarray(unmasked.log_probs))[:, 0, [0, 2]]
    np.testing.assert_allclose(probs[:, 0, [0, 2]], p_ref / p_ref.sum(-1, keepdims=True), rtol=1e-5)
    samples = np.asarray(dist.sample(jax.random.PRNGKey(10)))
    assert np.all(samples[:, 0] != 1) and samples[0, 2] == 3
    assert np.all(np.asarray(dist.mode())[:, 0] != 1)
    # Entropy and its gradient stay finite with masked logits.
    grad = jax.grad(lambda p: apply(p, x, jnp.asarray(mask)).entropy().sum())(params)
    assert all(np.all(np.isfinite(g)) for g in jax.tree_util.tree_leaves(grad))
    assert np.all(np.isfinite(np.asarray(dist.entropy())))


# ------------------------------------------------------------------------------------------ models
def test_actors_and_critics_shapes_and_separate_parameters():
    obs = jnp.ones((T, B, F))
    resets = jnp.zeros((T, B), bool)
    mask = jnp.ones((T, B, sum(NVEC)), bool)
    key = jax.random.PRNGKey(11)
    for actor in (RecurrentActor(NVEC, hidden=H), FeedForwardActor(NVEC, hidden=H)):
        carry = actor.initialize_carry(B)
        params = actor.init(key, carry, obs, resets, mask)
        new_carry, dist = actor.apply(params, carry, obs, resets, mask)
        assert new_carry.shape == carry.shape and dist.logits.shape == (T, B, 3, 4)
        assert dist.log_prob(jnp.zeros((T, B, 3), jnp.int32)).shape == (T, B)
        _, d1 = actor.apply(params, carry, obs[0], resets[0], method="step")
        np.testing.assert_allclose(d1.logits, dist.logits[0], atol=1e-6)
        assert "head" in params["params"]
    assert RecurrentActor(NVEC, hidden=H).initialize_carry(B).shape == (B, H)
    assert FeedForwardActor(NVEC).initialize_carry(B).shape == (B, 0)
    for critic in (RecurrentCritic(hidden=H), FeedForwardCritic(hidden=H)):
        carry = critic.initialize_carry(B)
        params = critic.init(key, carry, obs, resets)
        new_carry, values = critic.apply(params, carry, obs, resets)
        assert new_carry.shape == carry.shape and values.shape == (T, B)
        # The critic has a value head and no policy head (JaxMARL's critic once applied the actor).
        head = params["params"]["head"]["Dense_0"]["kernel"]
        assert head.shape == (H, 1)


def test_recurrent_actor_under_jit_and_vmap_over_parameter_sets():
    actor = RecurrentActor(NVEC, hidden=H)
    carry = actor.initialize_carry(B)
    obs = jax.random.normal(jax.random.PRNGKey(12), (T, B, F))
    resets = jnp.zeros((T, B), bool).at[3].set(True)
    keys = jax.random.split(jax.random.PRNGKey(13), 2)
    population = jax.jit(jax.vmap(lambda k: actor.init(k, carry, obs, resets)))(keys)

    def log_probs(params, obs):
        _, dist = actor.apply(params, carry, obs, resets)
        return dist.log_prob(dist.mode())  # (T, B)

    batched = jax.jit(jax.vmap(log_probs, in_axes=(0, None)))(population, obs)
    assert batched.shape == (2, T, B)
    for i in range(2):
        member = jax.tree_util.tree_map(lambda leaf, i=i: leaf[i], population)
        np.testing.assert_allclose(batched[i], log_probs(member, obs), atol=1e-5)
    assert not np.allclose(batched[0], batched[1])


# ------------------------------------------------------------------------------------------ Gaussian
def test_gaussian_log_prob_and_entropy_against_scipy():
    from scipy.stats import norm

    rng = np.random.default_rng(0)
    mean = rng.normal(size=(B, 3)).astype(np.float32)
    log_std = np.array([-1.0, 0.0, 0.7], np.float32)
    dist = DiagGaussian(mean=jnp.asarray(mean), log_std=jnp.asarray(log_std))
    actions = rng.normal(size=(B, 3)).astype(np.float32) * 2.0
    std = np.exp(log_std)
    ref_lp = norm.logpdf(actions, loc=mean, scale=std).sum(-1)  # summed over action dimensions
    ref_ent = np.broadcast_to(norm.entropy(scale=std).sum(), (B,))
    np.testing.assert_allclose(dist.log_prob(jnp.asarray(actions)), ref_lp, rtol=1e-5)
    np.testing.assert_allclose(dist.entropy(), ref_ent, rtol=1e-5)
    assert dist.log_prob(jnp.asarray(actions)).shape == dist.entropy().shape == (B,)
    # The log-prob depends on the action (a trainer's ratio would be 1 otherwise) ...
    assert not np.allclose(dist.log_prob(jnp.asarray(actions)), dist.log_prob(dist.mode()))
    # ... and is largest at the mean: greedy evaluation acts with it.
    np.testing.assert_array_equal(dist.mode(), mean)
    assert np.all(dist.log_prob(dist.mode()) > dist.log_prob(jnp.asarray(actions)))


def test_gaussian_sample_statistics():
    mean = jnp.array([0.5, -2.0], jnp.float32)
    log_std = jnp.log(jnp.array([0.3, 1.5], jnp.float32))
    dist = DiagGaussian(mean=jnp.broadcast_to(mean, (20000, 2)), log_std=log_std)
    samples = np.asarray(dist.sample(jax.random.PRNGKey(14)))
    assert samples.shape == (20000, 2) and samples.dtype == np.float32
    # Standard errors: 0.3/141 and 1.5/141 for the means, about std/200 for the stds.
    np.testing.assert_allclose(samples.mean(0), [0.5, -2.0], atol=0.03)
    np.testing.assert_allclose(samples.std(0), [0.3, 1.5], rtol=0.03)
    assert np.abs(np.corrcoef(samples.T)[0, 1]) < 0.03  # independent dimensions
    # Unbounded: a wide Gaussian samples beyond [-1, 1]; the env boundary clips, not the head.
    assert np.any(np.abs(samples[:, 1]) > 1.0)


def test_gaussian_head_init_clip_and_mask():
    head = GaussianHead(2, log_std_init=-0.5)
    x = jax.random.normal(jax.random.PRNGKey(15), (B, H)) * 3.0
    params = head.init(jax.random.PRNGKey(16), x)
    p = params["params"]
    np.testing.assert_array_equal(p["log_std"], [-0.5, -0.5])
    kernel = np.asarray(p["Dense_0"]["kernel"])  # (8, 2): orthogonal columns at the policy gain
    np.testing.assert_allclose(kernel.T @ kernel, 1e-4 * np.eye(2), atol=1e-9)
    dist = head.apply(params, x)
    assert dist.mean.shape == (B, 2) and np.all(np.abs(np.asarray(dist.mean)) < 0.5)
    # The learned log-std is clipped where it is used, not in the parameter.
    for raw, used in ((10.0, LOG_STD_MAX), (-50.0, LOG_STD_MIN)):
        wild = {"params": {**p, "log_std": jnp.full((2,), raw)}}
        np.testing.assert_allclose(head.apply(wild, x).log_std, [used, used])
    with pytest.raises(ValueError, match="takes no action_mask"):
        head.apply(params, x, jnp.ones((B, 2), bool))


def test_continuous_actor_shapes_step_and_gradients():
    obs = jax.random.normal(jax.random.PRNGKey(17), (T, B, F))
    resets = jnp.zeros((T, B), bool).at[2].set(True)
    for recurrent in (True, False):
        actor = Actor(continuous_dim=2, hidden=H, recurrent=recurrent, log_std_init=-1.0)
        assert actor.continuous and not Actor(NVEC).continuous
        carry = actor.initialize_carry(B)
        params = jax.jit(actor.init)(jax.random.PRNGKey(18), carry, obs, resets)
        assert set(params["params"]["head"]) == {"Dense_0", "log_std"}
        _, dist = jax.jit(actor.apply)(params, carry, obs, resets)
        assert isinstance(dist, DiagGaussian) and dist.mean.shape == (T, B, 2)
        np.testing.assert_allclose(dist.entropy(), 2 * (0.5 + 0.5 * np.log(2 * np.pi) - 1.0))
        step = jax.jit(lambda p, c, x, r, actor=actor: actor.apply(p, c, x, r, method="step"))
        c = carry
        for t in range(T):
            c, d = step(params, c, obs[t], resets[t])
            np.testing.assert_allclose(d.mean, dist.mean[t], atol=1e-5)
        if recurrent:
            continue  # gradients through the head do not depend on the trunk; skip the GRU's compile
        actions = jnp.ones((T, B, 2))

        def lp(params, actions=actions, actor=actor, carry=carry):
            return actor.apply(params, carry, obs, resets)[1].log_prob(actions).sum()

        grads = jax.jit(jax.grad(lp))(params)["params"]["head"]
        assert np.all(np.asarray(grads["log_std"]) != 0.0)
        assert np.any(np.asarray(grads["Dense_0"]["kernel"]) != 0.0)
    with pytest.raises(ValueError, match="not both"):
        Actor(NVEC, continuous_dim=2).init(jax.random.PRNGKey(0), jnp.zeros((B, 64)), obs, resets)
    with pytest.raises(ValueError, match="needs num_actions"):
        Actor().init(jax.random.PRNGKey(0), jnp.zeros((B, 64)), obs, resets)


# ------------------------------------------------------------------------------------------ CNN
CHW = (2, 5, 6)  # odd, non-square grid: catches H/W swaps and exercises SAME pooling's round-up


def _np_conv_same(x: np.ndarray, kernel: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """3x3 SAME cross-correlation, NHWC, the way flax's ``nn.Conv`` computes it."""
    n, h, w, _ = x.shape
    pad = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    out = np.zeros((n, h, w, kernel.shape[-1]))
    for dy in range(3):
        for dx in range(3):
            out += np.einsum("nhwc,cf->nhwf", pad[:, dy : dy + h, dx : dx + w], kernel[dy, dx])
    return out + bias


def _np_max_pool_same(x: np.ndarray) -> np.ndarray:
    """2x2 stride-2 SAME max-pool: odd sizes are padded at the end with -inf (XLA's SAME split)."""
    n, h, w, c = x.shape
    ho, wo = -(-h // 2), -(-w // 2)
    pad = np.full((n, 2 * ho, 2 * wo, c), -np.inf)
    pad[:, :h, :w] = x
    return pad.reshape(n, ho, 2, wo, 2, c).max(axis=(2, 4))


def _np_encoder(
    params: dict, flat: np.ndarray, chw: tuple[int, int, int], stages: int
) -> np.ndarray:
    """NumPy forward of a :class:`ConvEncoder` without LayerNorm: the layout reference."""
    c, h, w = chw
    y = flat.reshape(-1, c, h, w).transpose(0, 2, 3, 1)
    for i in range(stages):
        p = params[f"conv_{i}"]
        y = np.maximum(_np_max_pool_same(_np_conv_same(y, np.asarray(p["kernel"]), p["bias"])), 0)
    y = y.reshape(y.shape[0], -1)
    for name in sorted(params["mlp"]):
        p = params["mlp"][name]
        y = np.maximum(y @ np.asarray(p["kernel"]) + np.asarray(p["bias"]), 0)
    return y


def test_conv_encoder_matches_numpy_reference_under_leading_axes():
    enc = ConvEncoder(CHW, channels=(3, 4), hidden=(7, 5), layer_norm=False)
    x = jax.random.uniform(jax.random.PRNGKey(20), (T, B, int(np.prod(CHW))))
    params = enc.init(jax.random.PRNGKey(21), x)["params"]
    # 5x6 → pooled 3x3 → 2x2, so the flatten order of a 2x2x4 map reaches the first Dense layer.
    assert params["mlp"]["dense_0"]["kernel"].shape == (2 * 2 * 4, 7)
    params = jax.tree_util.tree_map(  # non-zero biases, so a misplaced bias would show
        lambda p: p + 0.1 * jax.random.normal(jax.random.PRNGKey(22), p.shape), params
    )
    out = enc.apply({"params": params}, x)
    assert out.shape == (T, B, 5)
    ref = _np_encoder(params, np.asarray(x).reshape(T * B, -1), CHW, 2).reshape(T, B, 5)
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-5)


def test_cnn_actor_pixel_reaches_its_own_channel_and_neighbourhood():
    """Flat index ``c*H*W + y*W + x`` is pixel (y, x) of channel c: the first conv sees it only in
    its 3x3 neighbourhood, only through the kernel's input-channel c, and the policy changes."""
    c, h, w = CHW
    actor = FeedForwardActor(NVEC, hidden=H, encoder="cnn", obs_shape=CHW, cnn_channels=(3, 4, 4))
    obs = jax.random.uniform(jax.random.PRNGKey(23), (1, 1, c * h * w))
    resets = jnp.zeros((1, 1), bool)
    carry = actor.initialize_carry(1)
    params = actor.init(jax.random.PRNGKey(24), carry, obs, resets)
    ch, py, px = 1, 3, 4
    poked = obs.at[0, 0, ch * h * w + py * w + px].add(1.0)

    def conv0(o):
        (_, dist), state = actor.apply(
            params, carry, o, resets, capture_intermediates=True, mutable=["intermediates"]
        )
        inter = state["intermediates"]["trunk"]["torso"]["conv_0"]["__call__"][0]
        return dist, np.asarray(inter)[0]  # (H, W, 3)

    d0, a0 = conv0(obs)
    d1, a1 = conv0(poked)
    diff = np.abs(a1 - a0).max(axis=-1)  # (H, W)
    near = np.zeros((h, w), bool)
    near[py - 1 : py + 2, px - 1 : px + 2] = True
    assert np.all(diff[near] > 0) and np.all(diff[~near] == 0)
    kernel = np.asarray(params["params"]["trunk"]["torso"]["conv_0"]["kernel"])  # (3, 3, C, F)
    # The centre output moves by exactly the kernel's centre tap of input channel `ch`.
    np.testing.assert_allclose(a1[py, px] - a0[py, px], kernel[1, 1, ch], rtol=1e-4, atol=1e-5)
    assert not np.allclose(d0.logits, d1.logits)


def test_cnn_actor_critic_shapes_step_and_gradients():
    f = int(np.prod(CHW))
    obs = jax.random.uniform(jax.random.PRNGKey(25), (T, B, f))
    resets = jnp.zeros((T, B), bool).at[2].set(True)
    key = jax.random.PRNGKey(26)
    actor = RecurrentActor(NVEC, hidden=H, encoder="cnn", obs_shape=CHW, cnn_channels=(4, 4, 4))
    critic = RecurrentCritic(hidden=H, encoder="cnn", obs_shape=CHW, cnn_channels=(4, 4, 4))
    a_carry, c_carry = actor.initialize_carry(B), critic.initialize_carry(B)
    assert a_carry.shape == (B, H)
    a_params = actor.init(key, a_carry, obs, resets)
    c_params = critic.init(key, c_carry, obs, resets)
    new_carry, dist = actor.apply(a_params, a_carry, obs, resets)
    assert new_carry.shape == (B, H) and dist.logits.shape == (T, B, 3, 4)
    _, d0 = actor.apply(a_params, a_carry, obs[0], resets[0], method="step")
    np.testing.assert_allclose(d0.logits, dist.logits[0], atol=1e-5)
    _, values = critic.apply(c_params, c_carry, obs, resets)
    assert values.shape == (T, B)
    assert "rnn" in a_params["params"]["trunk"] and "conv_2" in a_params["params"]["trunk"]["torso"]

    def loss(ap, cp):
        _, d = actor.apply(ap, a_carry, obs, resets)
        _, v = critic.apply(cp, c_carry, obs, resets)
        return d.log_prob(jnp.zeros((T, B, 3), jnp.int32)).sum() + jnp.square(v).sum()

    ga, gc = jax.grad(loss, argnums=(0, 1))(a_params, c_params)
    for grads in (ga, gc):
        leaves = jax.tree_util.tree_leaves(grads)
        assert all(np.all(np.isfinite(g)) for g in leaves)
        for i in range(3):
            assert np.abs(grads["params"]["trunk"]["torso"][f"conv_{i}"]["kernel"]).sum() > 0


def test_cnn_invalid_configuration_errors():
    x = jnp.zeros((1, 1, int(np.prod(CHW))))
    carry, resets = jnp.zeros((1, 0)), jnp.zeros((1, 1), bool)
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="unknown encoder 'rnn'; allowed: mlp, cnn"):
        FeedForwardActor(NVEC, encoder="rnn").init(key, carry, x, resets)
    with pytest.raises(ValueError, match="'obs_shape' = \\(\\) must be \\(C, H, W\\)"):
        FeedForwardActor(NVEC, encoder="cnn").init(key, carry, x, resets)
    with pytest.raises(ValueError, match="input has 60 features but obs_shape \\(2, 5, 5\\)"):
        FeedForwardCritic(encoder="cnn", obs_shape=(2, 5, 5)).init(key, carry, x, resets)
    with pytest.raises(ValueError, match="'channels' = \\(\\) must be one or more"):
        FeedForwardCritic(encoder="cnn", obs_shape=CHW, cnn_channels=()).init(key, carry, x, resets)


def test_mappo_cnn_config_and_env_checks():
    with pytest.raises(ValueError, match="mappo: 'cnn_channels' = '16,x' is not allowed"):
        make_config({"cnn_channels": "16,x"})
    with pytest.raises(ValueError, match="mappo: 'encoder'"):
        make_config({"encoder": "rnn"})
    assert make_config({"cnn_channels": [8, 4]}).cnn_channels == "8,4"
    with pytest.raises(ValueError, match=r"needs env\.obs_shape_chw .*cuetest-v0"):
        default_networks(CueEnv(), make_config({"encoder": "cnn"}))
    env = stigmax.make("search-track-v0", grid_size=8, num_agents=2)
    actor, critic = default_networks(env, make_config({"encoder": "cnn", "cnn_channels": "8,8"}))
    assert actor.obs_shape == env.obs_shape_chw and critic.obs_shape == env.state_shape_chw
    assert actor.cnn_channels == (8, 8) and critic.encoder == "cnn"
    _, local = default_networks(env, make_config({"encoder": "cnn", "critic": "local"}))
    assert local.obs_shape == env.obs_shape_chw
    mlp_actor, mlp_critic = default_networks(env, make_config({}))
    assert mlp_actor.encoder == "mlp" and mlp_critic.encoder == "mlp"


def test_tiny_cnn_ippo_update_on_search_track_is_finite():
    env = stigmax.make("search-track-v0", grid_size=8, num_agents=2)
    cfg = make_config(
        dict(
            encoder="cnn",
            cnn_channels="4,8,8",
            critic="local",
            recurrent=False,
            hidden=16,
            num_envs=2,
            rollout_len=8,
            chunk_len=8,
            epochs=1,
            layer_norm=False,
            total_env_steps=16,
            shard=False,
        )
    )
    trainer = MAPPO(env, cfg)
    ts = trainer.init(jax.random.PRNGKey(0))
    ts, metrics = jax.jit(trainer.update)(ts)
    assert int(ts.update) == 1
    # `episode/*` means are NaN when no episode ended in the 8 steps; the update's own must be finite.
    assert int(metrics["episodes"]) == 0 or np.isfinite(metrics["episode/return"])
    for name in UPDATE_METRICS:
        assert np.all(np.isfinite(np.asarray(metrics[name]))), name
    assert float(metrics["grad_norm_actor"]) > 0 and float(metrics["grad_norm_critic"]) > 0


@pytest.mark.parametrize("hw", [(8, 8), (5, 7)])
def test_loop_friendly_conv_and_pool_match_lax_and_flax(hw):
    """conv2d_same (its value and both gradients) equals lax.conv SAME, and max_pool_2x2 equals
    nn.max_pool SAME, on even and odd grids: the custom VJP only changes how the gradient runs."""
    from stigmax.nets.core import conv2d_same, max_pool_2x2

    x = jax.random.normal(jax.random.PRNGKey(0), (3, *hw, 4))
    kernel = jax.random.normal(jax.random.PRNGKey(1), (3, 3, 4, 5))

    def ref(x, k):
        return jax.lax.conv_general_dilated(
            x, k, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")
        )

    np.testing.assert_allclose(conv2d_same(x, kernel), ref(x, kernel), rtol=1e-5, atol=1e-5)

    def loss(f):
        return lambda x, k: jnp.sum(jnp.sin(f(x, k)) * jnp.arange(5.0))

    want = jax.grad(loss(ref), (0, 1))(x, kernel)
    got = jax.jit(jax.grad(loss(conv2d_same), (0, 1)))(x, kernel)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
    pooled = max_pool_2x2(x)
    np.testing.assert_array_equal(pooled, nn.max_pool(x, (2, 2), (2, 2), "SAME"))
    assert pooled.shape == (3, (hw[0] + 1) // 2, (hw[1] + 1) // 2, 4)
