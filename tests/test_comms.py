"""Communication model against Python double loops, loss statistics and the delay line's history."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from stigmax.core import comms
from stigmax.core.arena import Obstacles


def make_obstacles():
    circles = np.array([[3.0, 3.0, 1.0], [7.0, 6.0, 1.2], [5.0, 5.0, 3.0]], np.float32)
    rects = np.array([[4.5, 0.5, 5.5, 4.0], [1.0, 6.0, 3.0, 7.0], [0.0, 0.0, 9.0, 9.0]], np.float32)
    return Obstacles(
        jnp.asarray(circles),
        jnp.array([True, True, False]),  # the big inactive slots would block everything
        jnp.asarray(rects),
        jnp.array([True, True, False]),
    )


def cross(o, a, b):
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def proper_cross(p, q, a, b):
    """Segments p–q and a–b cross at a point interior to both (orientation test)."""
    return cross(p, q, a) * cross(p, q, b) < 0 and cross(a, b, p) * cross(a, b, q) < 0


def ref_blocked(p, q, obs: Obstacles) -> bool:
    p, q = np.asarray(p, np.float64), np.asarray(q, np.float64)
    for (cx, cy, r), on in zip(
        np.asarray(obs.circles, np.float64), np.asarray(obs.circle_active), strict=True
    ):
        if not on:
            continue
        c, d = np.array([cx, cy]), q - p
        t = 0.0 if d @ d == 0 else min(1.0, max(0.0, (c - p) @ d / (d @ d)))
        if np.linalg.norm(p + t * d - c) < r:
            return True
    for (x0, y0, x1, y1), on in zip(
        np.asarray(obs.rects, np.float64), np.asarray(obs.rect_active), strict=True
    ):
        if not on:
            continue
        if any(x0 < e[0] < x1 and y0 < e[1] < y1 for e in (p, q)):
            return True
        corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
        if any(
            proper_cross(p, q, a, b)
            for a, b in zip(corners, corners[1:] + corners[:1], strict=True)
        ):
            return True
    return False


def ref_graph(pos, alive, radius, obs=None):
    n = len(pos)
    adj = np.zeros((n, n), bool)
    for i in range(n):
        for j in range(n):
            if i != j and alive[i] and alive[j]:
                if math.dist(pos[i].tolist(), pos[j].tolist()) <= radius:
                    adj[i, j] = obs is None or not ref_blocked(pos[i], pos[j], obs)
    return adj


def swarm(seed: int, n: int, size: float = 9.0):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.0, size, (n, 2)).astype(np.float32)
    alive = rng.uniform(size=n) > 0.15
    return pos, alive


def test_comm_graph_range_and_line_of_sight_match_double_loop():
    pos, alive = swarm(0, 40)
    obs = make_obstacles()
    graph = jax.jit(comms.comm_graph)
    plain = np.asarray(graph(pos, alive, 4.0))
    los = np.asarray(graph(pos, alive, 4.0, obstacles=obs))
    ref_plain, ref_los = ref_graph(pos, alive, 4.0), ref_graph(pos, alive, 4.0, obs)
    np.testing.assert_array_equal(plain, ref_plain)
    np.testing.assert_array_equal(los, ref_los)
    assert ref_los.sum() > 50 and (ref_plain & ~ref_los).sum() > 50  # shadowing matters here
    for adj in (plain, los):
        np.testing.assert_array_equal(adj, adj.T)
        assert not adj.diagonal().any()
        assert not adj[~alive].any() and not adj[:, ~alive].any()


def test_segment_blocked_cases_and_broadcasting():
    obs = make_obstacles()
    p = jnp.array(
        [
            [1.0, 3.0],  # through circle 0
            [1.0, 4.0],  # tangent to circle 0 (y = 4): not blocked
            [4.0, 2.0],  # through rect 0 (x 4.5..5.5)
            [4.0, 4.0],  # along rect 0's top edge, y = 4: not blocked
            [3.0, 3.0],  # starts inside circle 0
            [0.5, 8.5],  # clear
            [0.5, 5.0],  # ends exactly on rect 1's bottom edge: touching only
        ]
    )
    q = jnp.array(
        [[5.0, 3.0], [5.0, 4.0], [6.0, 2.0], [6.0, 4.0], [3.5, 3.0], [8.5, 8.5], [2.0, 6.0]]
    )
    got = jax.jit(comms.segment_blocked)(p, q, obs)
    np.testing.assert_array_equal(got, [True, False, True, False, True, False, False])
    # (3, 4, 2) against (4, 2): every start to every end.
    rng = np.random.default_rng(1)
    starts = rng.uniform(0, 9, (3, 4, 2)).astype(np.float32)
    ends = rng.uniform(0, 9, (4, 2)).astype(np.float32)
    got = np.asarray(jax.jit(comms.segment_blocked)(starts, ends, obs))
    assert got.shape == (3, 4)
    ref = [[ref_blocked(starts[a, b], ends[b], obs) for b in range(4)] for a in range(3)]
    np.testing.assert_array_equal(got, ref)
    assert not np.asarray(comms.segment_blocked(starts, ends, Obstacles.empty(2, 2))).any()


def test_drop_messages_statistics():
    n = 200
    adj = jnp.asarray(~np.eye(n, dtype=bool))
    drop = jax.jit(comms.drop_messages)
    key = jax.random.PRNGKey(0)
    np.testing.assert_array_equal(drop(key, adj, 0.0), adj)
    assert not np.asarray(drop(key, adj, 1.0)).any()
    got = np.asarray(drop(key, adj, 0.3))
    links = n * (n - 1)
    assert not got.diagonal().any()
    assert abs(got.sum() / links - 0.7) < 0.015  # ~6 σ
    both = (got & got.T).sum() / links  # directions independent: 0.7² both ways
    assert abs(both - 0.49) < 0.02
    sparse = jnp.asarray(np.random.default_rng(0).uniform(size=(n, n)) < 0.1)
    assert not np.asarray(drop(key, sparse, 0.3) & ~sparse).any()  # never creates links
    assert not np.array_equal(drop(jax.random.PRNGKey(1), adj, 0.3), got)


def test_delay_line_returns_what_was_pushed_latency_steps_ago():
    n, max_latency, steps = 5, 3, 7
    rng = np.random.default_rng(2)
    payloads = rng.normal(size=(steps, n, 2, 3)).astype(np.float32)
    masks = rng.uniform(size=(steps, n, n)) < 0.5
    line = comms.delay_init(n, (2, 3), max_latency)
    assert line.max_latency == max_latency and line.payloads.shape == (4, n, 2, 3)
    push, read = jax.jit(comms.delay_push), jax.jit(comms.delay_read)
    for t in range(steps):
        line = push(line, jnp.asarray(payloads[t]), jnp.asarray(masks[t]))
        for lat in range(max_latency + 1):
            payload, received = read(line, jnp.int32(lat))
            if t - lat >= 0:
                np.testing.assert_array_equal(payload, payloads[t - lat])
                np.testing.assert_array_equal(received, masks[t - lat])
            else:
                assert not np.asarray(received).any(), (t, lat)
    # An integer payload buffer keeps its dtype.
    ints = comms.delay_init(n, (), 0, dtype=jnp.int32)
    ints = comms.delay_push(ints, jnp.arange(n), jnp.ones((n, n), bool))
    payload, received = comms.delay_read(ints, 0)
    assert payload.dtype == jnp.int32 and np.asarray(received).all()


def test_delay_read_fractional_rounds_each_sender_to_floor_or_ceil():
    n, max_latency, steps = 16, 3, 4
    rng = np.random.default_rng(5)
    payloads = rng.normal(size=(steps, n, 2)).astype(np.float32)
    masks = rng.uniform(size=(steps, n, n)) < 0.5
    line = comms.delay_init(n, (2,), max_latency)
    for t in range(steps):
        line = comms.delay_push(line, jnp.asarray(payloads[t]), jnp.asarray(masks[t]))
    keys = jax.random.split(jax.random.PRNGKey(3), 400)
    read = jax.jit(jax.vmap(comms.delay_read_fractional, in_axes=(None, None, 0)))

    # Whole latencies (and latencies clipped to the line) are delay_read, whatever the key.
    for lat, whole in [(0.0, 0), (1.0, 1), (2.0, 2), (3.0, 3), (7.5, 3), (-1.0, 0)]:
        pay, rec = read(line, jnp.float32(lat), keys[:8])
        want_pay, want_rec = comms.delay_read(line, whole)
        np.testing.assert_array_equal(pay, np.broadcast_to(want_pay, pay.shape))
        np.testing.assert_array_equal(rec, np.broadcast_to(want_rec, rec.shape))
    np.testing.assert_array_equal(read(line, jnp.float32(0.0), keys[:1])[0][0], payloads[-1])

    # 0.8 steps: each sender is one step late with probability 0.8, all its receivers alike.
    pay, rec = map(np.asarray, read(line, jnp.float32(0.8), keys))
    newest, older = payloads[-1], payloads[-2]
    late = (pay == older[None]).all(-1)  # (K, N)
    on_time = (pay == newest[None]).all(-1)
    assert (late ^ on_time).all()  # every sender's payload is one of the two, whole
    assert abs(late.mean() - 0.8) < 0.03
    assert 0.6 < late.mean(0).min() and late.mean(0).max() < 0.95  # per sender, not per agent
    # The received column of a sender comes from the same step as its payload.
    want = np.where(late[:, None, :], masks[-2][None], masks[-1][None])
    np.testing.assert_array_equal(rec, want)
    # Different senders draw independently.
    assert 0 < late.all(1).mean() < 0.1

    # Before two pushes, the late senders' messages have not arrived yet.
    fresh = comms.delay_push(
        comms.delay_init(n, (2,), max_latency), jnp.asarray(payloads[0]), jnp.ones((n, n), bool)
    )
    pay, rec = map(np.asarray, read(fresh, jnp.float32(0.5), keys[:50]))
    late = ~rec.any(1)  # (K, N) senders whose column is empty
    assert 0.4 < late.mean() < 0.6
    np.testing.assert_array_equal(rec, np.broadcast_to(~late[:, None, :], rec.shape))


def ref_max_merge(maps, received, payload):
    out = maps.copy()
    for i in range(len(maps)):
        for j in range(len(maps)):
            if received[i, j]:
                out[i] = np.maximum(out[i], payload[j])
    return out


def test_max_merge_matches_loop():
    rng = np.random.default_rng(3)
    n = 6
    maps = rng.normal(size=(n, 4, 5)).astype(np.float32)
    sent = rng.normal(size=(n, 4, 5)).astype(np.float32)
    received = rng.uniform(size=(n, n)) < 0.4
    received[0] = False  # a receiver that heard nothing keeps its map
    merge = jax.jit(comms.max_merge)
    np.testing.assert_array_equal(merge(maps, received), ref_max_merge(maps, received, maps))
    np.testing.assert_array_equal(merge(maps, received, sent), ref_max_merge(maps, received, sent))
    np.testing.assert_array_equal(merge(maps, received)[0], maps[0])
    counts = rng.integers(-5, 5, (n, 7)).astype(np.int32)
    got = merge(counts, received)
    assert got.dtype == jnp.int32
    np.testing.assert_array_equal(got, ref_max_merge(counts, received, counts))
    seen = rng.uniform(size=(n, 7)) < 0.2
    np.testing.assert_array_equal(merge(seen, received), ref_max_merge(seen, received, seen))


def test_message_bytes():
    rng = np.random.default_rng(4)
    received = rng.uniform(size=(8, 8)) < 0.5
    per, total = jax.jit(comms.message_bytes)(received, 12.0)
    np.testing.assert_array_equal(per, [12.0 * received[i].sum() for i in range(8)])
    assert float(total) == 12.0 * received.sum()
    sizes = rng.integers(1, 100, 8).astype(np.float32)
    per, total = jax.jit(comms.message_bytes)(received, sizes)
    ref = [sum(sizes[j] for j in range(8) if received[i, j]) for i in range(8)]
    np.testing.assert_allclose(per, ref)
    assert float(total) == sum(ref)


def test_jit_vmap_step():
    """One full communication step, batched over environments with per-env radius, loss, latency."""
    batch = 2
    n = 12
    obs = make_obstacles()
    pos = np.stack([swarm(10 + b, n)[0] for b in range(batch)])
    alive = np.stack([swarm(10 + b, n)[1] for b in range(batch)])
    radius = jnp.array([4.0, 6.0])
    loss = jnp.array([0.0, 1.0])
    latency = jnp.array([0, 1], jnp.int32)
    maps = np.random.default_rng(5).uniform(size=(batch, n, 3)).astype(np.float32)

    def step(key, pos, alive, radius, loss, latency, maps):
        adj = comms.comm_graph(pos, alive, radius, obstacles=obs)
        received = comms.drop_messages(key, adj, loss)
        line = comms.delay_init(n, (3,), 2)
        line = comms.delay_push(line, maps, received)
        line = comms.delay_push(line, maps * 0.0, received)
        sent, got = comms.delay_read(line, latency)
        return adj, comms.max_merge(maps, got, sent), comms.message_bytes(got, 10.0)[1]

    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    adj, merged, total = jax.jit(jax.vmap(step))(keys, pos, alive, radius, loss, latency, maps)
    assert adj.shape == (batch, n, n) and merged.shape == (batch, n, 3)
    for b in range(batch):
        ref_adj = ref_graph(pos[b], alive[b], float(radius[b]), obs)
        np.testing.assert_array_equal(adj[b], ref_adj)
    # env 0: no loss, latency 0 reads the zero payload pushed last, so maps are unchanged.
    np.testing.assert_array_equal(merged[0], maps[0])
    assert float(total[0]) == 10.0 * ref_graph(pos[0], alive[0], 4.0, obs).sum()
    # env 1: everything is lost.
    np.testing.assert_array_equal(merged[1], maps[1])
    assert float(total[1]) == 0.0
    # And with loss 0 and latency 1 the real maps arrive.
    fn = functools.partial(step, keys[0], pos[1], alive[1], radius[1], 0.0, 1)
    _, merged1, _ = jax.jit(fn)(maps[1])
    ref_adj = ref_graph(pos[1], alive[1], 6.0, obs)
    np.testing.assert_array_equal(merged1, ref_max_merge(maps[1], ref_adj, maps[1]))
