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
    line = comms.delay_push(state.line, message(block, state), sent)
    inbox, received = comms.delay_read_fractional(
        line, params.latency_ms / 1000.0 / params.dt, k_lat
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
