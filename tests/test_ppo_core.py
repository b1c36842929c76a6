"""The shared PPO core against slow, obvious references (Python loops and numpy)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from stigmax.algos import ppo_core as pc
from stigmax.nets import ResetGRU

GAMMA, LAM = 0.9, 0.8


# ------------------------------------------------------------------------------------------ GAE
def gae_loop(r, v, nv, d, c, gamma, lam):
    """The textbook recursion, one element at a time."""
    T, B = r.shape
    adv = np.zeros((T, B))
    for b in range(B):
        nxt = 0.0
        for t in reversed(range(T)):
            delta = r[t, b] + gamma * (0.0 if d[t, b] else nv[t, b]) - v[t, b]
            cont = 0.0 if (d[t, b] or c[t, b]) else 1.0
            nxt = delta + gamma * lam * cont * nxt
            adv[t, b] = nxt
    return adv, adv + v


def _rollout(seed=0, T=7, B=3):
    rng = np.random.default_rng(seed)
    r = rng.normal(size=(T, B)).astype(np.float32)
    v = rng.normal(size=(T, B)).astype(np.float32)
    nv = rng.normal(size=(T, B)).astype(np.float32)
    d = np.zeros((T, B), bool)
    c = np.zeros((T, B), bool)
    d[2, 0] = d[4, 1] = d[6, 2] = True  # terminations mid-rollout and at the end
    c[3, 0] = c[1, 2] = c[5, 1] = True  # truncations mid-rollout
    return r, v, nv, d, c


def test_gae_matches_python_loop_with_terminations_and_truncations():
    r, v, nv, d, c = _rollout()
    adv, ret = pc.gae(*map(jnp.asarray, (r, v, nv, d)), GAMMA, LAM, truncated=jnp.asarray(c))
    ref_adv, ref_ret = gae_loop(r, v, nv, d, c, GAMMA, LAM)
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, ref_ret, rtol=1e-5, atol=1e-5)
    # Without a truncated mask it is the same as an all-False one.
    adv0, _ = pc.gae(*map(jnp.asarray, (r, v, nv, d)), GAMMA, LAM)
    ref0, _ = gae_loop(r, v, nv, d, np.zeros_like(c), GAMMA, LAM)
    np.testing.assert_allclose(adv0, ref0, rtol=1e-5, atol=1e-5)


def test_gae_truncation_keeps_bootstrap_and_cuts_the_future():
    r, v, nv, d, c = _rollout()
    adv, _ = pc.gae(*map(jnp.asarray, (r, v, nv, d)), GAMMA, LAM, truncated=jnp.asarray(c))
    # Truncated at t=3 (column 0): one-step TD error with the bootstrap kept.
    np.testing.assert_allclose(adv[3, 0], r[3, 0] + GAMMA * nv[3, 0] - v[3, 0], rtol=1e-6)
    # Terminated at t=2 (column 0): bootstrap dropped.
    np.testing.assert_allclose(adv[2, 0], r[2, 0] - v[2, 0], rtol=1e-6)
    # Nothing after the truncation reaches the steps up to it.
    r2, v2, nv2 = r.copy(), v.copy(), nv.copy()
    r2[4:, 0] += 100.0
    v2[4:, 0] -= 50.0
    nv2[4:, 0] += 7.0
    adv2, _ = pc.gae(*map(jnp.asarray, (r2, v2, nv2, d)), GAMMA, LAM, truncated=jnp.asarray(c))
    np.testing.assert_array_equal(adv2[:4, 0], adv[:4, 0])


def test_gae_under_jit_and_vmap():
    rolls = [_rollout(seed) for seed in range(3)]
    stacked = [jnp.asarray(np.stack(x)) for x in zip(*rolls, strict=True)]  # (S, T, B)
    fn = jax.jit(jax.vmap(lambda r, v, nv, d, c: pc.gae(r, v, nv, d, GAMMA, LAM, truncated=c)))
    adv, _ = fn(*stacked)
    for s, roll in enumerate(rolls):
        np.testing.assert_allclose(adv[s], gae_loop(*roll, GAMMA, LAM)[0], rtol=1e-5, atol=1e-5)


def test_next_values_from_shifts_and_appends():
    v = jnp.arange(6.0).reshape(3, 2)
    nv = pc.next_values_from(v, jnp.array([10.0, 11.0]))
    np.testing.assert_array_equal(nv, [[2, 3], [4, 5], [10, 11]])


# ------------------------------------------------------------------------------------------ value norm
def test_value_normalizer_matches_numpy_ema_with_mask():
    decay = 0.9  # small enough that the EMA visibly differs from a plain running mean
    norm = pc.ValueNormalizer(decay=decay)
    rng = np.random.default_rng(1)
    stats = norm.init()
    m = m2 = db = 0.0
    for i in range(4):
        x = rng.normal(3.0, 2.0, size=(5, 4)).astype(np.float32)
        mask = rng.random((5, 4)) > 0.3
        x_bad = np.where(mask, x, 1e6).astype(np.float32)  # masked entries must not count
        stats = norm.update(stats, jnp.asarray(x_bad), jnp.asarray(mask))
        m = decay * m + (1 - decay) * x[mask].mean()
        m2 = decay * m2 + (1 - decay) * (x[mask] ** 2).mean()
        db = decay * db + (1 - decay)
        if i == 0:
            mean0, _ = norm.mean_var(stats)
            # Debiasing: the first update gives the batch's own mean, not (1 - decay) times it.
            np.testing.assert_allclose(mean0, x[mask].mean(), rtol=1e-5)
    mean, var = norm.mean_var(stats)
    ref_mean = m / db
    ref_var = max(m2 / db - ref_mean**2, 1e-2)
    np.testing.assert_allclose(mean, ref_mean, rtol=1e-5)
    np.testing.assert_allclose(var, ref_var, rtol=1e-4)
    y = jnp.array([-1.0, 0.5, 4.0])
    np.testing.assert_allclose(
        norm.normalize(stats, y), (y - ref_mean) / np.sqrt(ref_var), rtol=1e-4
    )
    np.testing.assert_allclose(norm.denormalize(stats, norm.normalize(stats, y)), y, atol=1e-5)


def test_value_normalizer_default_decay_floor_and_empty_mask():
    norm = pc.ValueNormalizer()
    assert norm.decay == 0.99999 and norm.var_floor == 1e-2
    stats = norm.update(norm.init(), jnp.full((4,), 5.0))
    mean, var = norm.mean_var(stats)
    np.testing.assert_allclose(mean, 5.0, rtol=1e-4)
    np.testing.assert_allclose(var, 1e-2)  # a constant return is floored, not divided by ~0
    same = norm.update(stats, jnp.full((4,), -3.0), jnp.zeros((4,), bool))
    for a, b in zip(jax.tree_util.tree_leaves(same), jax.tree_util.tree_leaves(stats), strict=True):
        np.testing.assert_array_equal(a, b)


def test_normalize_advantages_ignores_masked_entries():
    rng = np.random.default_rng(2)
    adv = rng.normal(2.0, 3.0, size=(6, 5)).astype(np.float32)
    mask = rng.random((6, 5)) > 0.4
    out = pc.normalize_advantages(jnp.asarray(adv), jnp.asarray(mask))
    perturbed = np.where(mask, adv, -1e4).astype(np.float32)
    out2 = pc.normalize_advantages(jnp.asarray(perturbed), jnp.asarray(mask))
    np.testing.assert_array_equal(out, out2)
    sel = adv[mask]
    np.testing.assert_allclose(
        np.asarray(out)[mask], (sel - sel.mean()) / (sel.std() + 1e-5), rtol=1e-5
    )
    assert np.all(np.asarray(out)[~mask] == 0.0)


# ------------------------------------------------------------------------------------------ losses
def np_huber(e, delta):
    return 0.5 * e**2 if abs(e) <= delta else delta * (abs(e) - 0.5 * delta)


def np_losses(nlp, olp, adv, v, vo, ret, ent, mask, clip_eps=0.2, vclip=0.2, delta=10.0):
    """Per-entry reference written by cases, averaged over the active entries."""
    pol, val, kl, clipf = [], [], [], []
    for i in np.flatnonzero(mask):
        ratio = np.exp(nlp[i] - olp[i])
        clipped_ratio = min(max(ratio, 1 - clip_eps), 1 + clip_eps)
        pol.append(-min(ratio * adv[i], clipped_ratio * adv[i]))
        v_c = vo[i] + min(max(v[i] - vo[i], -vclip), vclip)
        val.append(max(np_huber(v[i] - ret[i], delta), np_huber(v_c - ret[i], delta)))
        kl.append((ratio - 1) - np.log(ratio))
        clipf.append(float(abs(ratio - 1) > clip_eps))
    return np.mean(pol), np.mean(val), np.mean(ent[mask]), np.mean(kl), np.mean(clipf)


def _loss_batch():
    # Entries chosen to hit every branch: ratio above/below the clip with both advantage signs, a value
    # moving past the clip on both sides, and Huber errors beyond ±delta (the reference's bug is at -delta).
    ratio = np.array([1.5, 1.5, 0.5, 0.5, 1.1, 0.95, 1.3, 0.7])
    adv = np.array([1.0, -1.0, 1.0, -1.0, 2.0, -0.5, 0.3, -2.0])
    olp = np.linspace(-2.0, -0.5, 8)
    nlp = olp + np.log(ratio)
    vo = np.array([0.0, 1.0, -1.0, 0.5, 2.0, 0.0, 0.0, 3.0])
    v = vo + np.array([0.5, -0.5, 0.1, -0.1, 0.3, -0.4, 0.0, 0.05])
    ret = np.array([2.0, -20.0, 15.0, 0.4, -1.0, 0.3, -30.0, 3.0])
    ent = np.linspace(0.5, 1.2, 8)
    mask = np.array([True, True, True, True, True, True, False, True])
    return [x.astype(np.float32) for x in (nlp, olp, adv, v, vo, ret, ent)], mask


def test_ppo_losses_match_numpy_and_hand_values():
    arrays, mask = _loss_batch()
    total, info = pc.ppo_losses(*map(jnp.asarray, arrays), jnp.asarray(mask))
    ref = np_losses(*arrays, mask)
    got = (info.policy_loss, info.value_loss, info.entropy, info.approx_kl, info.clip_fraction)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(total, ref[0] + 1.0 * ref[1] - 0.01 * ref[2], rtol=1e-5)
    # Hand values of single entries: the surrogate takes the pessimistic side of the clip.
    one = jnp.ones((1,), bool)

    def pol(ratio, adv):
        args = [jnp.array([np.log(ratio)]), jnp.zeros(1), jnp.array([adv])] + [jnp.zeros(1)] * 4
        return float(pc.ppo_losses(*args, one)[1].policy_loss)

    assert pol(1.5, 1.0) == pytest.approx(-1.2)  # clipped at 1 + eps
    assert pol(1.5, -1.0) == pytest.approx(1.5)  # unclipped: the worse side
    assert pol(0.5, -1.0) == pytest.approx(0.8)  # clipped at 1 - eps
    assert pol(0.5, 1.0) == pytest.approx(-0.5)  # unclipped

    def val(v, v_old, ret):
        z = jnp.zeros(1)
        v, v_old, ret = (jnp.array([x]) for x in (v, v_old, ret))
        return float(pc.ppo_losses(z, z, z, v, v_old, ret, z, one)[1].value_loss)

    # The clipped prediction (0.2) is further from the return than the new one (1.0), so it counts.
    assert val(1.0, 0.0, 1.0) == pytest.approx(0.5 * 0.8**2)
    assert val(0.1, 0.0, 1.0) == pytest.approx(0.5 * 0.9**2)  # inside the clip
    assert val(0.0, 0.0, -25.0) == pytest.approx(10.0 * (25.0 - 5.0))  # linear below -delta too


def test_reverse_kl_penalty_estimates_kl_new_old_and_enters_the_loss():
    """Over actions drawn from pi_old, the reverse-KL term converges to the exact KL(new || old)
    of two categoricals (not the forward KL, which differs for these), never goes negative, and
    adds kl_coef times itself to the total."""
    p_old = np.array([0.6, 0.25, 0.1, 0.05])
    p_new = np.array([0.25, 0.25, 0.25, 0.25])
    exact_reverse = float(np.sum(p_new * np.log(p_new / p_old)))
    exact_forward = float(np.sum(p_old * np.log(p_old / p_new)))
    assert abs(exact_reverse - exact_forward) > 0.05  # the test can tell the two apart
    acts = np.random.default_rng(0).choice(4, size=200_000, p=p_old)
    olp, nlp = np.log(p_old)[acts], np.log(p_new)[acts]
    z = jnp.zeros(acts.shape)
    args = (jnp.asarray(nlp), jnp.asarray(olp), z, z, z, z, z)
    _, info = pc.ppo_losses(*args)
    assert float(info.reverse_kl) == pytest.approx(exact_reverse, rel=0.02)
    assert float(info.approx_kl) == pytest.approx(exact_forward, rel=0.02)
    t0, _ = pc.ppo_losses(*args, ent_coef=0.0)
    t1, _ = pc.ppo_losses(*args, ent_coef=0.0, kl_coef=0.5)
    assert float(t1 - t0) == pytest.approx(0.5 * float(info.reverse_kl), rel=1e-4)
    # Per entry r log r - (r - 1) >= 0, so even a tiny batch never rewards moving away.
    r = jnp.linspace(0.05, 4.0, 50)
    _, small = pc.ppo_losses(jnp.log(r), jnp.zeros(50), *[jnp.zeros(50)] * 5)
    assert float(small.reverse_kl) > 0.0

    # Its gradient pulls the new logits back towards the old ones.
    def penalty(logits: jax.Array) -> jax.Array:
        new = jax.nn.log_softmax(logits)[acts[:5000]]
        return pc.ppo_losses(new, jnp.asarray(olp[:5000]), *[jnp.zeros(5000)] * 5)[1].reverse_kl

    logits = jnp.log(jnp.asarray(p_new, jnp.float32))
    g = jax.grad(
        lambda lg: pc.ppo_losses(
            jax.nn.log_softmax(lg)[acts[:5000]],
            jnp.asarray(olp[:5000]),
            *[jnp.zeros(5000)] * 5,
            ent_coef=0.0,
            kl_coef=1.0,
        )[0]
    )(logits)
    stepped = logits - 0.5 * g
    assert float(penalty(stepped)) < float(penalty(logits))


def test_masked_entries_change_neither_losses_nor_gradients():
    arrays, mask = _loss_batch()
    nlp, olp, adv, v, vo, ret, ent = arrays
    bad = [x.copy() for x in arrays]
    for x, junk in zip(bad, (50.0, -50.0, 1e6, np.inf, -1e6, np.nan, 1e9), strict=True):
        x[~mask] = junk

    def loss(nlp_, v_, rest):
        return pc.ppo_losses(nlp_, rest[0], rest[1], v_, *rest[2:], jnp.asarray(mask))

    grad_fn = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))
    rest = [jnp.asarray(x) for x in (olp, adv, vo, ret, ent)]
    bad_rest = [jnp.asarray(bad[i]) for i in (1, 2, 4, 5, 6)]
    (t1, i1), g1 = grad_fn(jnp.asarray(nlp), jnp.asarray(v), rest)
    (t2, i2), g2 = grad_fn(jnp.asarray(bad[0]), jnp.asarray(bad[3]), bad_rest)
    np.testing.assert_array_equal(t1, t2)
    leaves1, leaves2 = jax.tree_util.tree_leaves((i1, g1)), jax.tree_util.tree_leaves((i2, g2))
    for a, b in zip(leaves1, leaves2, strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.all(np.asarray(g1[0])[~mask] == 0.0) and np.all(np.isfinite(np.asarray(g2[1])))


# ------------------------------------------------------------------------------------------ optimiser
def test_make_optimizer_clips_then_adam():
    lr, eps = 0.1, 1e6  # a huge eps makes Adam's step proportional to the (clipped) gradient
    tx = pc.make_optimizer(lr, max_grad_norm=1.0, eps=eps)
    params = {"w": jnp.zeros(2)}
    grads = {"w": jnp.array([30.0, 40.0])}  # norm 50, clipped to norm 1
    updates, _ = tx.update(grads, tx.init(params), params)
    clipped = np.array([0.6, 0.8])
    np.testing.assert_allclose(updates["w"], -lr * clipped / (np.abs(clipped) + eps), rtol=1e-4)
    assert isinstance(tx, optax.GradientTransformation)


# ------------------------------------------------------------------------------------------ chunking
def test_chunk_round_trip_and_start_carries():
    T, B, L, H = 6, 2, 3, 4
    x = jnp.arange(T * B * 5, dtype=jnp.float32).reshape(T, B, 5)
    resets = jnp.arange(T * B).reshape(T, B) % 4 == 0
    hid = jnp.arange(T * B * H, dtype=jnp.float32).reshape(T, B, H)
    chunks = pc.chunk_sequences({"x": x, "resets": resets}, L)
    assert chunks["x"].shape == (L, (T // L) * B, 5) and chunks["resets"].shape == (L, 4)
    for c in range(T // L):
        for b in range(B):
            np.testing.assert_array_equal(chunks["x"][:, c * B + b], x[c * L : (c + 1) * L, b])
    back = pc.unchunk_sequences(chunks, T // L)
    np.testing.assert_array_equal(back["x"], x)
    np.testing.assert_array_equal(back["resets"], resets)
    starts = pc.chunk_start_carries(hid, L)
    assert starts.shape == ((T // L) * B, H)
    for c in range(T // L):
        for b in range(B):
            np.testing.assert_array_equal(starts[c * B + b], hid[c * L, b])


def test_chunking_rejects_lengths_that_would_cross_the_rollout():
    with pytest.raises(ValueError, match="not a multiple of chunk_len=4"):
        pc.chunk_sequences(jnp.zeros((10, 2)), 4)
    with pytest.raises(ValueError, match="not a multiple"):
        pc.chunk_start_carries(jnp.zeros((10, 2, 3)), 3)
    with pytest.raises(ValueError, match="positive"):
        pc.chunk_sequences(jnp.zeros((10, 2)), 0)


def test_chunked_gru_reproduces_the_rollout():
    """Stored pre-step carries + chunked resets give the same outputs as the unbroken sequence."""
    T, B, F, H, L = 6, 2, 3, 4, 3
    gru = ResetGRU(H)
    key_x, key_p = jax.random.split(jax.random.PRNGKey(0))
    xs = jax.random.normal(key_x, (T, B, F))
    resets = jnp.zeros((T, B), bool).at[3, 0].set(True).at[4, 1].set(True)  # one at a chunk start
    carry0 = jnp.ones((B, H)) * 0.3
    params = gru.init(key_p, carry0, xs, resets)

    @jax.jit
    def rollout(params, carry, xs, resets):
        def body(c, inp):
            x, r = inp
            c_next, y = gru.apply(params, c, x, r, method="step")
            return c_next, (c, y)  # store the carry passed *into* the step

        _, (hiddens, ys) = jax.lax.scan(body, carry, (xs, resets))
        return hiddens, ys

    hiddens, ys = rollout(params, carry0, xs, resets)
    data = pc.chunk_sequences({"xs": xs, "resets": resets}, L)
    _, ys_chunked = jax.jit(gru.apply)(
        params, pc.chunk_start_carries(hiddens, L), data["xs"], data["resets"]
    )
    np.testing.assert_allclose(pc.unchunk_sequences(ys_chunked, T // L), ys, atol=1e-5)
