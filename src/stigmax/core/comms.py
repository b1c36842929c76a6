"""The communication model every scenario shares: who can talk, what gets lost, and how late.

A step of communication is four pure pieces, composed by the scenario:

1. :func:`comm_graph`: the symmetric link graph, by range and (optionally) line of sight, since
   buildings shadow radio in urban maps;
2. :func:`drop_messages`: independent per-direction packet loss, so ``received`` may be asymmetric
   even though links are not;
3. :class:`DelayLine`: a fixed-size ring buffer delaying payloads and masks by a traced latency, so
   a latency sweep is a ``vmap`` over one compile (:func:`delay_read_fractional` for latencies that
   are not a whole number of steps);
4. :func:`max_merge`: the receiver-side fusion of shared maps (coverage, visited cells, pheromone
   maxima), plus :func:`message_bytes` for bandwidth accounting.

Convention: ``received[i, j]`` means *i received j's message* (rows are receivers), so a receiver's
inbox is a row and ``received @ payload`` sums what it heard.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
from flax import struct

from stigmax.core.arena import Obstacles

Array = jax.Array

_FAR = 1e9
_PARALLEL = 1e-12


def segment_blocked(p: Array, q: Array, obstacles: Obstacles) -> Array:
    """Whether the segment ``p → q`` passes through the interior of an active obstacle.

    A segment that only touches an obstacle (tangent to a circle, along a rectangle's edge from
    outside, ending on its boundary) is not blocked; one with an endpoint strictly inside is.

    Args:
        p: ``(..., 2)`` segment starts.
        q: ``(..., 2)`` segment ends (broadcast against ``p``).
        obstacles: the obstacle slots; inactive slots never block.

    Returns:
        ``(...)`` bool.
    """
    p, q = jnp.broadcast_arrays(jnp.asarray(p, jnp.float32), jnp.asarray(q, jnp.float32))
    blocked = jnp.zeros(p.shape[:-1], bool)
    px, py = p[..., 0, None], p[..., 1, None]  # (..., 1)
    dx, dy = q[..., 0, None] - px, q[..., 1, None] - py
    if obstacles.circles.shape[0]:
        c = obstacles.circles  # (M, 3)
        # Closest point of the segment to each centre, by clamped projection.
        len2 = dx * dx + dy * dy
        t = ((c[:, 0] - px) * dx + (c[:, 1] - py) * dy) / jnp.where(len2 > 0, len2, 1.0)
        t = jnp.clip(t, 0.0, 1.0)  # (..., M)
        ex = px + t * dx - c[:, 0]
        ey = py + t * dy - c[:, 1]
        hit = obstacles.circle_active & (ex * ex + ey * ey < c[:, 2] ** 2)
        blocked = blocked | jnp.any(hit, axis=-1)
    if obstacles.rects.shape[0]:
        r = obstacles.rects  # (M, 4)
        tx_in, tx_out = _slab(px, dx, r[:, 0], r[:, 2])  # (..., M)
        ty_in, ty_out = _slab(py, dy, r[:, 1], r[:, 3])
        t_in = jnp.maximum(jnp.maximum(tx_in, ty_in), 0.0)
        t_out = jnp.minimum(jnp.minimum(tx_out, ty_out), 1.0)
        # Strict: a segment that only grazes a corner or ends on an edge does not cross.
        hit = obstacles.rect_active & (t_in < t_out)
        blocked = blocked | jnp.any(hit, axis=-1)
    return blocked


def _slab(o: Array, d: Array, lo: Array, hi: Array) -> tuple[Array, Array]:
    """Entry and exit parameters of ``lo <= o + t·d <= hi``; a parallel segment is in or out."""
    parallel = jnp.abs(d) < _PARALLEL
    inv = 1.0 / jnp.where(parallel, 1.0, d)
    t1 = (lo - o) * inv
    t2 = (hi - o) * inv
    inside = (o > lo) & (o < hi)  # strict, as in segment_blocked: sliding along an edge is clear
    t_in = jnp.where(parallel, jnp.where(inside, -_FAR, _FAR), jnp.minimum(t1, t2))
    t_out = jnp.where(parallel, jnp.where(inside, _FAR, -_FAR), jnp.maximum(t1, t2))
    return t_in, t_out


def comm_graph(
    pos: Array, alive: Array, radius: Array | float, *, obstacles: Obstacles | None = None
) -> Array:
    """Symmetric link graph: ``adj[i, j]`` when both are alive, ``i != j`` and in range.

    In range means centre distance ``<= radius``. With ``obstacles`` a link also needs line of
    sight: the segment between the two must not cross an active obstacle (:func:`segment_blocked`).
    Costs ``O(N² · M)`` for ``M`` obstacle slots.

    Args:
        pos: ``(N, 2)`` positions.
        alive: ``(N,)`` bool.
        radius: communication range; may be traced.
        obstacles: shadowing obstacles, or ``None`` for range only.

    Returns:
        ``(N, N)`` bool, symmetric, False on the diagonal.
    """
    n = pos.shape[0]
    x, y = pos[:, 0], pos[:, 1]
    dx = x[:, None] - x[None, :]  # (N, N)
    dy = y[:, None] - y[None, :]
    r = jnp.asarray(radius, jnp.float32)
    adj = alive[:, None] & alive[None, :] & ~jnp.eye(n, dtype=bool) & (dx * dx + dy * dy <= r * r)
    if obstacles is not None and (obstacles.circles.shape[0] or obstacles.rects.shape[0]):
        blocked = segment_blocked(pos[:, None, :], pos[None, :, :], obstacles)  # (N, N)
        # p→q and q→p may round differently; either blocking blocks both, keeping adj symmetric.
        adj = adj & ~(blocked | blocked.T)
    return adj


def drop_messages(key: Array, adj: Array, loss_prob: Array | float) -> Array:
    """Drops each directed link of ``adj`` independently with probability ``loss_prob``.

    Args:
        key: PRNG key.
        adj: ``(N, N)`` bool links.
        loss_prob: drop probability in ``[0, 1]``; may be traced. 0 keeps every link, 1 none.

    Returns:
        ``received (N, N)`` bool: ``received[i, j]`` when j's message reached i.
    """
    u = jax.random.uniform(key, adj.shape, jnp.float32)  # in [0, 1)
    return adj & (u >= loss_prob)


@struct.dataclass
class DelayLine:
    """Ring buffer of the last ``max_latency + 1`` steps of payloads and received masks."""

    payloads: Array  # (L, N, *payload_shape), L = max_latency + 1
    received: Array  # (L, N, N) bool
    head: Array  # () int32, slot of the most recent push
    pushes: Array  # () int32, pushes so far, saturating at L

    @property
    def max_latency(self) -> int:
        """The largest latency this line can deliver (static)."""
        return self.received.shape[0] - 1


def delay_init(
    num_agents: int,
    payload_shape: Sequence[int],
    max_latency: int,
    dtype: jnp.dtype = jnp.float32,
) -> DelayLine:
    """An empty delay line; every argument is static (they fix the buffer's shape)."""
    if max_latency < 0:
        raise ValueError(f"max_latency must be >= 0, got {max_latency}")
    length = max_latency + 1
    return DelayLine(
        payloads=jnp.zeros((length, num_agents, *payload_shape), dtype),
        received=jnp.zeros((length, num_agents, num_agents), bool),
        head=jnp.asarray(length - 1, jnp.int32),  # so the first push lands in slot 0
        pushes=jnp.zeros((), jnp.int32),
    )


def delay_push(line: DelayLine, payload: Array, received: Array) -> DelayLine:
    """Records this step's ``payload (N, ...)`` and ``received (N, N)``, overwriting the oldest."""
    length = line.received.shape[0]
    head = (line.head + 1) % length
    return line.replace(
        payloads=line.payloads.at[head].set(payload.astype(line.payloads.dtype)),
        received=line.received.at[head].set(received),
        head=head,
        pushes=jnp.minimum(line.pushes + 1, length),
    )


def delay_read(line: DelayLine, latency: Array | int) -> tuple[Array, Array]:
    """What was pushed ``latency`` steps ago (0 = the latest push).

    Args:
        line: the delay line.
        latency: traced int, clipped to ``[0, max_latency]``.

    Returns:
        ``(payload (N, ...), received (N, N))``. Before ``latency + 1`` pushes, ``received`` is all
        False (nothing was sent that long ago) and ``payload`` is zeros.
    """
    length = line.received.shape[0]
    latency = jnp.clip(jnp.asarray(latency, jnp.int32), 0, length - 1)
    slot = (line.head - latency) % length
    received = line.received[slot] & (latency < line.pushes)
    return line.payloads[slot], received


def delay_read_fractional(
    line: DelayLine,
    latency: Array | float,
    key: Array,
    read: Callable[[DelayLine, Array], tuple[Array, Array]] | None = None,
) -> tuple[Array, Array]:
    """What arrives now under a latency of ``latency`` steps that need not be an integer.

    A control step is often longer than the radio latency (200 ms against a 250 ms step), so the
    delay of each sender's packet is ``floor(latency)`` or ``ceil(latency)`` steps, the later with
    probability ``latency − floor(latency)``: the mean delay is ``latency``, drawn per sender and
    step (a broadcast packet reaches all its receivers equally late).

    Args:
        line: the delay line.
        latency: traced float, clipped to ``[0, max_latency]``.
        key: PRNG key for the per-sender rounding.
        read: how an integer latency is read (default :func:`delay_read`; a scenario may pass an
            equivalent that suits its sizes better).

    Returns:
        ``(payload (N, ...), received (N, N))`` as :func:`delay_read`, sender by sender.
    """
    read = read or delay_read
    lat = jnp.clip(jnp.asarray(latency, jnp.float32), 0.0, float(line.max_latency))
    lo = jnp.floor(lat).astype(jnp.int32)
    hi = jnp.minimum(lo + 1, line.max_latency)
    pay_lo, rec_lo = read(line, lo)
    pay_hi, rec_hi = read(line, hi)
    n = line.received.shape[1]
    late = jax.random.uniform(key, (n,)) < (lat - lo)  # (N,) per sender
    extra = (1,) * (pay_lo.ndim - 1)
    payload = jnp.where(late.reshape((n, *extra)), pay_hi, pay_lo)
    received = jnp.where(late[None, :], rec_hi, rec_lo)
    return payload, received


def max_merge(maps: Array, received: Array, payload: Array | None = None) -> Array:
    """Each receiver's map fused with everything it received: element-wise max.

    ``out[i] = max(maps[i], max_{j : received[i, j]} payload[j])``. The max over senders is a
    single masked reduction, which XLA can fuse so the ``(N, N, ...)`` broadcast need not be stored.

    Args:
        maps: ``(N, ...)`` each agent's map (float, int or bool).
        received: ``(N, N)`` bool, rows are receivers.
        payload: ``(N, ...)`` what each agent sent; default ``maps``.

    Returns:
        ``(N, ...)`` same dtype as ``maps``.
    """
    payload = maps if payload is None else payload.astype(maps.dtype)
    if jnp.issubdtype(maps.dtype, jnp.floating):
        lowest = -jnp.inf
    elif maps.dtype == jnp.bool_:
        lowest = False
    else:
        lowest = jnp.iinfo(maps.dtype).min
    extra = (1,) * (maps.ndim - 1)
    mask = received.reshape(received.shape + extra)  # (N, N, 1...)
    heard = jnp.max(jnp.where(mask, payload[None], lowest), axis=1)  # (N, ...)
    return jnp.maximum(maps, heard)


def max_merge_by_sender(maps: Array, received: Array, payload: Array | None = None) -> Array:
    """:func:`max_merge`, one sender at a time: the same result, without the ``(N, N, ...)`` array.

    On CPU, XLA stores :func:`max_merge`'s masked ``(N, N, ...)`` broadcast before reducing it over
    the senders (``N²`` times the map in memory traffic). This folds the senders into the result
    one by one in a ``fori_loop`` instead (``N`` fused passes over ``(N, ...)``), which pays for
    large maps such as ``search-track-v0``'s ``(4, H, W)`` grids. A loop rather than an unrolled
    fold, because XLA fuses an unrolled fold with whatever computed ``payload`` and recomputes it
    once per sender: in ``search-track-v0``'s step the loop was 2.5-3.9x faster (4 and 16 drones).
    The maximum is exact: the result equals :func:`max_merge`'s for all inputs without NaN (the
    order of maxima can only matter for the sign of zeros of equal value and for NaN payloads).

    Args:
        maps: ``(N, ...)`` each agent's map (float, int or bool).
        received: ``(N, N)`` bool, rows are receivers.
        payload: ``(N, ...)`` what each agent sent; default ``maps``.

    Returns:
        ``(N, ...)`` same dtype as ``maps``.
    """
    if maps.dtype == jnp.bool_:
        return max_merge(maps, received, payload)
    payload = maps if payload is None else payload.astype(maps.dtype)
    lowest = -jnp.inf if jnp.issubdtype(maps.dtype, jnp.floating) else jnp.iinfo(maps.dtype).min
    extra = (1,) * (maps.ndim - 1)

    def fold(j: Array, out: Array) -> Array:
        heard = jnp.where(received[:, j].reshape((-1, *extra)), payload[j][None], lowest)
        return jnp.maximum(out, heard.astype(maps.dtype))

    return jax.lax.fori_loop(0, received.shape[1], fold, maps)


def message_bytes(received: Array, bytes_per_message: Array | float) -> tuple[Array, Array]:
    """Bytes each agent received this step, for bandwidth accounting.

    Args:
        received: ``(N, N)`` bool, rows are receivers.
        bytes_per_message: size of one message, scalar or per sender ``(N,)``; may be traced.

    Returns:
        ``(per_agent (N,) float32, total () float32)``.
    """
    n = received.shape[1]
    size = jnp.broadcast_to(jnp.asarray(bytes_per_message, jnp.float32), (n,))
    per_agent = jnp.sum(jnp.where(received, size[None, :], 0.0), axis=1)
    return per_agent, jnp.sum(per_agent)
