"""Agent–agent contacts: overlapping discs push each other apart.

Agent–obstacle and agent–wall contacts are :func:`stigmax.core.arena.push_out`; this module only
separates agents from each other. Callers usually run it first and ``push_out`` after, so that the
agent push can never leave an agent inside a wall.

Each overlapping pair is resolved symmetrically: both agents move half the overlap along the line
between their centres, so one pass exactly separates an isolated pair and momentum is conserved.
With many simultaneous contacts one pass leaves residual overlap; :func:`resolve_agent_collisions`
iterates (a Jacobi relaxation).

Small swarms use all-pairs; large ones the cell list of :mod:`stigmax.core.spatial`, whose ``cap``
bounds the agents seen per cell (see :func:`stigmax.core.spatial.grid_candidates`): an agent dropped
by an overflowing cell is still pushed by its neighbours but pushes none of them.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from stigmax.core import spatial

Array = jax.Array

# Centres closer than this are treated as coincident and separated along ±x.
_COINCIDENT = 1e-6


def _pair_push(
    dx: Array, dy: Array, pair_ok: Array, i_above_j: Array, radius: Array | float
) -> tuple[Array, Array]:
    """Half-overlap push on ``i`` from each ``(N, C)`` partner ``j``, with ``dx = x_i - x_j``."""
    diam = 2.0 * jnp.asarray(radius, jnp.float32)
    d2 = dx * dx + dy * dy
    touching = pair_ok & (d2 < diam * diam)  # (N, C)
    coincident = d2 < _COINCIDENT**2
    d = jnp.sqrt(jnp.where(coincident, 1.0, d2))  # 1.0 only keeps the division finite
    # Coincident centres have no normal; the higher index goes to +x, the lower to -x, so the two
    # pushes of a pair are still opposite and the pair separates deterministically.
    sign = jnp.where(i_above_j, 1.0, -1.0)
    nx = jnp.where(coincident, sign, dx / d)
    ny = jnp.where(coincident, 0.0, dy / d)
    depth = jnp.where(coincident, diam, diam - d)
    half = jnp.where(touching, 0.5 * depth, 0.0)
    push = jnp.stack([jnp.sum(half * nx, axis=1), jnp.sum(half * ny, axis=1)], axis=-1)
    return push.astype(jnp.float32), jnp.sum(touching, axis=1).astype(jnp.int32)


def agent_contacts(
    pos: Array,
    alive: Array,
    radius: Array | float,
    *,
    world_size: tuple[float, float],
    cap: int = 16,
    method: str = "auto",
    cell_size: float | None = None,
) -> tuple[Array, Array]:
    """Displacement that separates overlapping agent discs, and the number of contacts.

    Two alive agents are in contact when their centres are closer than ``2 · radius``. Each is
    displaced half the overlap along the pair normal, summed over all its contacts. Dead agents
    neither push nor are pushed.

    Args:
        pos: ``(N, 2)`` disc centres.
        alive: ``(N,)`` bool.
        radius: disc radius (all agents), scalar; may be traced.
        world_size: ``(width, height)`` static floats, used by the grid.
        cap: grid agents per cell, static.
        method: ``"allpairs"``, ``"grid"`` or ``"auto"`` (all-pairs for ``N <= 128``), static.
        cell_size: grid cell size, static, ``>= 2 · radius``; defaults to ``2 · radius`` when
            ``radius`` is a Python float and must be given when it is traced.

    Returns:
        ``(push (N, 2) float32, contacts (N,) int32)``: add ``push`` to ``pos`` to resolve.
    """
    n = pos.shape[0]
    x, y = pos[:, 0], pos[:, 1]
    self_idx = jnp.arange(n, dtype=jnp.int32)
    if spatial.resolve_method(method, n) == "allpairs":
        dx = x[:, None] - x[None, :]  # (N, N)
        dy = y[:, None] - y[None, :]
        pair_ok = alive[:, None] & alive[None, :] & ~jnp.eye(n, dtype=bool)
        i_above_j = self_idx[:, None] > self_idx[None, :]
        return _pair_push(dx, dy, pair_ok, i_above_j, radius)
    static_r = spatial.static_float(radius)
    reach = 2.0 * static_r if static_r is not None else radius
    cs = spatial.resolve_cell_size(cell_size, reach, "2·radius")
    cand, valid, _ = spatial.grid_candidates(
        pos, alive, cell_size=cs, world_size=world_size, cap=cap
    )  # (N, C)
    dx = x[:, None] - x[cand]  # (N, C)
    dy = y[:, None] - y[cand]
    pair_ok = valid & alive[:, None]
    return _pair_push(dx, dy, pair_ok, self_idx[:, None] > cand, radius)


def resolve_agent_collisions(
    pos: Array,
    alive: Array,
    radius: Array | float,
    *,
    world_size: tuple[float, float],
    iterations: int = 1,
    **kw: Any,
) -> tuple[Array, Array]:
    """Applies :func:`agent_contacts` ``iterations`` times (static; 0 leaves ``pos`` unchanged).

    The result is not clipped to the world: follow with :func:`stigmax.core.arena.push_out`.

    Args:
        pos: ``(N, 2)`` disc centres.
        alive: ``(N,)`` bool.
        radius: disc radius; may be traced.
        world_size: ``(width, height)`` static floats.
        iterations: relaxation passes, static.
        **kw: ``cap``, ``method``, ``cell_size`` for :func:`agent_contacts`.

    Returns:
        ``(new_pos (N, 2), contacts (N,) int32)``; ``contacts`` are those of the first pass, i.e. of
        the positions passed in.
    """
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")

    def contacts_at(p: Array) -> tuple[Array, Array]:
        return agent_contacts(p, alive, radius, world_size=world_size, **kw)

    push, contacts = contacts_at(pos)
    if iterations == 0:
        return pos, contacts
    pos = pos + push
    if iterations > 1:
        pos = jax.lax.fori_loop(1, iterations, lambda _, p: p + contacts_at(p)[0], pos)
    return pos, contacts
