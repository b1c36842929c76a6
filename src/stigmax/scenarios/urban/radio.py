"""``urban-v0``'s radio: the broadcast message and one round of delivery with shadowing, loss and
latency (the core model, :mod:`stigmax.core.comms`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.core import comms
from stigmax.scenarios.urban.types import UrbanParams, UrbanState
from stigmax.scenarios.urban.world import Block, obstacles

Array = jax.Array


def message(block: Block, state: UrbanState) -> Array:
    """``(N, NUM_MSG)`` what each robot broadcasts now (:data:`~.types.MSG_FEATURES`)."""
    m = state.reached.shape[1]
    left = jnp.sum(~state.reached, 1) / m
    return jnp.stack(
        [
            state.pos[:, 0] / block.size,
            state.pos[:, 1] / block.size,
            jnp.cos(state.heading),
            jnp.sin(state.heading),
            state.speed,
            left,
        ],
        -1,
    ).astype(jnp.float32)


def delay_push(line: comms.DelayLine, payload: Array, received: Array) -> comms.DelayLine:
    """:func:`stigmax.core.comms.delay_push` by a select over the ``L`` slots (same result).

    Under ``vmap`` the core's ``.at[head].set`` with a per-env head becomes a scatter, which
    XLA's CPU backend runs element by element; ``L`` is 1 to 3 here, so a select is cheaper.
    """
    length = line.received.shape[0]
    head = (line.head + 1) % length
    slot = (jnp.arange(length) == head)[:, None, None]
    return line.replace(
        payloads=jnp.where(slot, payload.astype(line.payloads.dtype)[None], line.payloads),
        received=jnp.where(slot, received[None], line.received),
        head=head,
        pushes=jnp.minimum(line.pushes + 1, length),
    )


def delay_read(line: comms.DelayLine, latency: Array) -> tuple[Array, Array]:
    """:func:`stigmax.core.comms.delay_read` by a chain of selects instead of a gather."""
    length = line.received.shape[0]
    latency = jnp.clip(jnp.asarray(latency, jnp.int32), 0, length - 1)
    slot = (line.head - latency) % length
    payload, received = line.payloads[0], line.received[0]
    for k in range(1, length):
        payload = jnp.where(slot == k, line.payloads[k], payload)
        received = jnp.where(slot == k, line.received[k], received)
    return payload, received & (latency < line.pushes)


def exchange(
    k_loss: Array, k_lat: Array, block: Block, state: UrbanState, params: UrbanParams
) -> tuple[UrbanState, Array, Array]:
    """One message round from the robots of ``state``: links need range and line of sight, each
    message is lost with ``packet_loss`` and arrives ``latency_ms`` late. Returns the state with
    its delay line, inbox, receptions and link qualities updated, and the bytes sent and
    received."""
    alive = state.alive
    talk = alive & (params.comm_rounds > 0)
    adj = comms.comm_graph(state.pos, talk, params.comm_range, obstacles=obstacles(block))
    sent = comms.drop_messages(k_loss, adj, params.packet_loss)
    line = delay_push(state.line, message(block, state), sent)
    inbox, received = comms.delay_read_fractional(
        line, params.latency_ms / 1000.0 / params.dt, k_lat, read=delay_read
    )
    received = received & alive[:, None] & alive[None, :]
    rate = params.link_quality_rate
    link_q = jnp.where(adj, (1 - rate) * state.link_q + rate * received, 0.0)
    msg_size = params.message_bytes + jnp.maximum(params.comm_rounds - 1, 0) * (
        params.extra_round_bytes
    )
    bytes_sent = jnp.sum(talk) * msg_size
    bytes_recv = jnp.sum(received) * msg_size
    new = state.replace(line=line, inbox=inbox, received=received, link_q=link_q)
    return new, bytes_sent, bytes_recv
