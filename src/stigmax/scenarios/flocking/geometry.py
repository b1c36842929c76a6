"""``flocking-v0``'s geometry helpers: unit vectors, all-pairs drone distances (followers and the
leader) and the connected components of the swarm graph. Pure functions on arrays."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from stigmax.scenarios.flocking.types import EPS

Array = jax.Array


def unit(v: Array) -> Array:
    """Rows of ``v`` scaled to unit length; zero rows stay zero."""
    norm = jnp.sqrt(jnp.sum(v**2, axis=-1, keepdims=True))
    return jnp.where(norm > EPS, v / jnp.maximum(norm, EPS), 0.0)


def drone_distances(pos: Array, alive: Array, leader_pos: Array) -> tuple[Array, Array]:
    """Centre distances between all drones, followers first and the leader last.

    Returns:
        ``(dist (N + 1, N + 1), node_alive (N + 1,))``; the diagonal and pairs with a dead drone
        hold ``inf``.
    """
    nodes = jnp.concatenate([pos, leader_pos[None]], axis=0)
    node_alive = jnp.concatenate([alive, jnp.ones((1,), bool)])
    dx = nodes[:, 0, None] - nodes[None, :, 0]
    dy = nodes[:, 1, None] - nodes[None, :, 1]
    d = jnp.sqrt(dx * dx + dy * dy)
    ok = node_alive[:, None] & node_alive[None, :] & ~jnp.eye(nodes.shape[0], dtype=bool)
    return jnp.where(ok, d, jnp.inf), node_alive


def component_sizes(adj: Array) -> Array:
    """Size of each node's connected component in the undirected graph ``adj`` ``(M, M)`` bool.

    Nodes with a false diagonal (dead) get 0. Reachability by repeated squaring: after ``k``
    squarings paths of up to ``2^k`` edges are covered, and no simple path is longer than ``M − 1``.
    """
    m = adj.shape[0]
    reach = adj.astype(jnp.float32)
    for _ in range(max(1, math.ceil(math.log2(max(m, 2))))):
        reach = (reach @ reach > 0.5).astype(jnp.float32)
    return jnp.sum(reach, axis=1)


def swarm_sizes(dist: Array, node_alive: Array, r_out: Array | float) -> Array:
    """``(N + 1,)`` size of each drone's swarm: its component of the graph linking alive drones
    closer than ``r_out`` (0 for the dead)."""
    adj = (dist < r_out) | (jnp.eye(dist.shape[0], dtype=bool) & node_alive[:, None])
    return component_sizes(adj)
