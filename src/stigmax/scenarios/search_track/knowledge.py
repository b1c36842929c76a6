"""What the nodes know: packed detection stamps, cell geometry, sensing and one communication round.

Nodes are the N drones and the base (node N); each keeps channels 0–3 of the maps and one packed
stamp per target (``docs/scenarios/search_track.md``).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from stigmax.core import comms
from stigmax.scenarios.search_track.types import (
    ALLIES,
    HOP_BASE,
    HOP_CAP,
    NEVER,
    NUM_SHARED,
    TARGETS,
    SearchTrackParams,
    SearchTrackState,
)

Array = jax.Array


def pack_stamp(time: Array, hops: Array) -> Array:
    """Packs a detection time and its hop count into one max-mergeable int32."""
    hops = jnp.clip(hops, 0, HOP_CAP)
    return (jnp.asarray(time, jnp.int32) * HOP_BASE + (HOP_CAP - hops)).astype(jnp.int32)


def stamp_time(stamp: Array) -> Array:
    """The detection time of packed stamps (−1: never detected)."""
    return jnp.floor_divide(stamp, HOP_BASE)


def stamp_hops(stamp: Array) -> Array:
    """The hop count of packed stamps (0: the node's own detection)."""
    return HOP_CAP - jnp.mod(stamp, HOP_BASE)


def forwarded(stamp: Array) -> Array:
    """What a sender puts on the air: the same stamps one hop further (never-detected ones as is)."""
    return jnp.where(stamp_hops(stamp) < HOP_CAP, stamp - 1, stamp)


def message_size_bytes(grid_size: int, num_targets: int) -> int:
    """Bytes of one message: channels 0–3 as float32 plus one int32 stamp per target."""
    return 4 * NUM_SHARED * grid_size * grid_size + 4 * num_targets


def cell_grid(h: int, w: int) -> tuple[Array, Array]:
    """``(ys (H, 1), xs (1, W))`` float32 cell coordinates."""
    ys = jnp.arange(h, dtype=jnp.float32)[:, None]
    xs = jnp.arange(w, dtype=jnp.float32)[None, :]
    return ys, xs


def discs(pos: Array, radius: Array | float, h: int, w: int) -> Array:
    """``(P, H, W)`` bool: cells within Euclidean ``radius`` of each of the ``P`` cells ``pos``."""
    ys, xs = cell_grid(h, w)
    p = pos.astype(jnp.float32)
    d2 = (xs[None] - p[:, 0, None, None]) ** 2 + (ys[None] - p[:, 1, None, None]) ** 2
    return d2 <= jnp.asarray(radius, jnp.float32) ** 2


def one_hot_cells(pos: Array, h: int, w: int) -> Array:
    """``(P, H, W)`` bool: the cell of each position."""
    ys = jnp.arange(h)[None, :, None]
    xs = jnp.arange(w)[None, None, :]
    return (ys == pos[:, 1, None, None]) & (xs == pos[:, 0, None, None])


def pair_within(a: Array, b: Array, radius: Array | float) -> Array:
    """``(A, B)`` bool: Euclidean cell distance ``<= radius``."""
    a, b = a.astype(jnp.float32), b.astype(jnp.float32)
    d2 = (a[:, 0, None] - b[None, :, 0]) ** 2 + (a[:, 1, None] - b[None, :, 1]) ** 2
    return d2 <= jnp.asarray(radius, jnp.float32) ** 2


def sense(
    pos: Array, alive: Array, targets: Array, params: SearchTrackParams, g: int
) -> tuple[Array, Array, Array]:
    """What the alive drones sense: marks ``(N + 1, 4, H, W)`` float32 for channels 0–3 (the
    base's row zero), ``seen_t (N, T)`` bool (the targets each drone senses) and ``disc_t
    (N, H, W)`` bool (the cells each searched for targets)."""
    n = pos.shape[0]
    disc_t = discs(pos, params.target_sensor_radius, g, g) & alive[:, None, None]
    disc_a = discs(pos, params.ally_sensor_radius, g, g) & alive[:, None, None]
    seen_t = pair_within(pos, targets, params.target_sensor_radius) & alive[:, None]  # (N, T)
    seen_a = (
        pair_within(pos, pos, params.ally_sensor_radius)
        & alive[:, None]
        & alive[None, :]
        & ~jnp.eye(n, dtype=bool)
    )  # (N, N)
    # The sensed targets' and allies' cells, written by a scatter of the (N, T) and (N, N) hits
    # rather than as any(hit & one-hot cell) per map cell: XLA fuses the latter into every cell's
    # computation, recomputing the moves and the hits H·W times.
    empty = jnp.zeros_like(disc_t)
    marks = jnp.stack([disc_t, empty, disc_a, empty], axis=1).astype(jnp.float32)
    rows = jnp.arange(n)[:, None]
    marks = marks.at[rows, TARGETS, targets[None, :, 1], targets[None, :, 0]].max(
        seen_t.astype(jnp.float32)
    )
    marks = marks.at[rows, ALLIES, pos[None, :, 1], pos[None, :, 0]].max(seen_a.astype(jnp.float32))
    marks = jnp.concatenate([marks, jnp.zeros((1, NUM_SHARED, g, g), jnp.float32)])
    return marks, seen_t, disc_t


def knowledge_step(
    key: Array,
    state: SearchTrackState,
    pos: Array,
    alive: Array,
    targets: Array,
    time: Array,
    params: SearchTrackParams,
    *,
    base: Array,
    max_latency: int,
) -> tuple[dict[str, Any], dict[str, Array]]:
    """Decay, sensing and one communication round at step ``time``: the updated knowledge fields
    of ``state`` and the step's statistics (detections, base updates, relay chains, traffic)."""
    n, g = pos.shape[0], state.maps.shape[-1]
    maps = state.maps * jnp.exp(-1.0 / params.map_decay_tau)
    marks, seen_t, disc_t = sense(pos, alive, targets, params, g)
    maps = jnp.maximum(maps, marks)
    own = jnp.where(seen_t, pack_stamp(time, 0), NEVER)
    stamps = jnp.maximum(state.stamps, jnp.concatenate([own, jnp.full_like(own[:1], NEVER)]))

    # Communication among the drones and the base (node n), through the core model.
    nodes = jnp.concatenate([pos, jnp.asarray(base)[None]]).astype(jnp.float32)
    node_alive = jnp.concatenate([alive, jnp.ones((1,), bool)])
    adj = comms.comm_graph(nodes, node_alive, params.comm_radius)
    sent = comms.drop_messages(key, adj, params.message_loss)
    line_maps = comms.delay_push(state.line_maps, maps, sent)
    line_stamps = comms.delay_push(state.line_stamps, forwarded(stamps), sent)
    if max_latency == 0:
        # The only slot is this step's push: what is heard is what was just sent, unaged (the
        # same values delay_read returns, without reading them back from the buffer).
        heard_maps, received, heard_stamps = maps, sent, forwarded(stamps)
    else:
        heard_maps, received = comms.delay_read(line_maps, params.latency)
        heard_stamps, _ = comms.delay_read(line_stamps, params.latency)
        # Delayed maps have aged since they were sent.
        age = jnp.clip(params.latency, 0, max_latency).astype(jnp.float32)
        heard_maps = heard_maps * jnp.exp(-age / params.map_decay_tau)
    maps = comms.max_merge_by_sender(maps, received, heard_maps)
    new_stamps = comms.max_merge(stamps, received, heard_stamps)
    # A drone is not its own ally: clear its own cell, where others saw it.
    own_cell = jnp.concatenate([one_hot_cells(pos, g, g), jnp.zeros((1, g, g), bool)])
    # A select on the allies channel rather than ``.at[:, ALLIES].set``, which becomes a scatter.
    is_allies = (jnp.arange(NUM_SHARED) == ALLIES)[None, :, None, None]
    maps = jnp.where(own_cell[:, None] & is_allies, 0.0, maps)

    base_old, base_new = state.stamps[n], new_stamps[n]
    # A fresher detection time; the same time over fewer hops is not a new detection.
    updated = stamp_time(base_new) > stamp_time(base_old)
    msg_bytes = float(message_size_bytes(g, targets.shape[0]))
    _, total_bytes = comms.message_bytes(received, msg_bytes)
    knowledge = {
        "maps": maps,
        "stamps": new_stamps,
        "line_maps": line_maps,
        "line_stamps": line_stamps,
        "visited": state.visited | jnp.any(disc_t, axis=0),
    }
    stats = {
        "detections": jnp.sum(jnp.any(seen_t, axis=0)).astype(jnp.int32),
        "base_updates": jnp.sum(updated).astype(jnp.int32),
        "relay_chains": jnp.sum(updated & (stamp_hops(base_new) >= 2)).astype(jnp.int32),
        "messages": jnp.sum(received).astype(jnp.int32),
        "bytes": total_bytes,
    }
    return knowledge, stats
