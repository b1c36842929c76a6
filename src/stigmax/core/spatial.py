"""Neighbour queries: exact all-pairs for small swarms, a sorted cell list for large ones.

All-pairs costs ``O(N²)`` time and memory, which is cheapest below ~128 agents (no sort, no
gather). Above that, agents are bucketed into square cells no smaller than the query radius, so
every neighbour of an agent lies in the 3×3 block of cells around its own; each agent then looks
at ``9 · cap`` candidates instead of ``N``.

The cell list is a sort, not a scatter: agents are ``argsort``-ed by cell id, and each queried
cell's run in the sorted order is found with ``searchsorted``. Nothing is sized by the number of
cells, so a huge world with a small radius costs no more memory than a small one. Array shapes
depend only on ``N``, ``cap`` and the static grid (world size and cell size), so a sweep over
positions or traced radii reuses one compile.

x and y are kept as separate ``(N, C)`` arrays throughout: ``(N, C, 2)`` tensors were 4–8× slower on
CPU, because the trailing axis of 2 defeats vectorisation.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

Array = jax.Array

#: ``method="auto"`` uses all-pairs up to this many agent slots and the grid above.
ALLPAIRS_MAX_AGENTS = 128

_METHODS = ("auto", "allpairs", "grid")


@struct.dataclass
class Neighbours:
    """The ``k`` nearest alive agents within a radius, nearest first.

    Invalid slots (fewer than ``k`` neighbours, or a dead querying agent) hold the querying agent's
    own index, so gathers with ``idx`` stay in bounds; always mask with ``valid``.
    """

    idx: Array  # (N, k) int32, neighbour indices, nearest first
    valid: Array  # (N, k) bool
    dist: Array  # (N, k) float32, centre distance; the radius in invalid slots
    count: Array  # (N,) int32, all alive agents within the radius (not capped at k)
    overflow: Array  # () int32, agents the grid dropped (always 0 for all-pairs)


def grid_shape(cell_size: float, world_size: tuple[float, float]) -> tuple[int, int]:
    """Number of cells ``(nx, ny)`` that tile ``world_size`` with cells of ``cell_size``.

    Raises:
        ValueError: for a non-positive cell size, or more cells than an int32 cell id can name.
    """
    if not cell_size > 0:
        raise ValueError(f"cell_size must be > 0, got {cell_size}")
    w, h = float(world_size[0]), float(world_size[1])
    nx = max(1, math.ceil(w / cell_size))
    ny = max(1, math.ceil(h / cell_size))
    if nx * ny >= 2**31 - 1:
        raise ValueError(f"grid of {nx}×{ny} cells is too large; use a larger cell_size")
    return nx, ny


def grid_candidates(
    pos: Array,
    alive: Array,
    *,
    cell_size: float,
    world_size: tuple[float, float],
    cap: int,
) -> tuple[Array, Array, Array]:
    """Candidate neighbours of every agent from a sorted cell list.

    Candidates of agent ``i`` are the alive agents ``j != i`` whose cell is in the 3×3 block around
    ``i``'s cell, so every alive agent within ``cell_size`` of ``i`` is a candidate (unless dropped,
    below). Positions outside the world are clipped to the border cells, so they still find their
    neighbours, only less efficiently. Rows of dead agents are filled too (they query from their
    position); mask them where that is unwanted.

    **Overflow.** At most ``cap`` agents are kept per cell: the ``cap`` lowest agent indices of that
    cell. The others are invisible to *every* agent's query (they still get their own candidate
    row). ``overflow`` counts these dropped alive agents; a caller that needs exact results should
    check it is 0 (or pick ``cap`` above the densest cell, e.g. ``(π/4)·cell_size²`` over the
    agents' footprint area for non-overlapping discs, plus margin).

    Args:
        pos: ``(N, 2)`` positions.
        alive: ``(N,)`` bool; dead agents are never candidates.
        cell_size: cell edge length, static Python float. Must be at least the query radius.
        world_size: ``(width, height)``, static Python floats; the grid tiles ``[0, w] × [0, h]``.
        cap: maximum agents kept per cell, static.

    Returns:
        ``(idx (N, 9·cap) int32, valid (N, 9·cap) bool, overflow () int32)``. Invalid slots hold
        ``i`` itself. Each alive agent appears at most once per row.
    """
    if cap < 1:
        raise ValueError(f"cap must be >= 1, got {cap}")
    n = pos.shape[0]
    nx, ny = grid_shape(cell_size, world_size)
    num_cells = nx * ny
    self_idx = jnp.arange(n, dtype=jnp.int32)

    # Clip in float before the cast: a far-away or non-finite coordinate must not wrap an int32.
    cx = jnp.clip(jnp.floor(pos[:, 0] / cell_size), 0, nx - 1).astype(jnp.int32)  # (N,)
    cy = jnp.clip(jnp.floor(pos[:, 1] / cell_size), 0, ny - 1).astype(jnp.int32)  # (N,)
    # Dead agents get a cell id past the last cell: they sort to the end and no query matches them.
    cell = jnp.where(alive, cy * nx + cx, num_cells)  # (N,)
    order = jnp.argsort(cell, stable=True).astype(jnp.int32)  # (N,) agent indices by cell
    sorted_cell = cell[order]  # (N,) non-decreasing

    # Rank of each agent within its own cell: those at rank >= cap are never handed out.
    first = jnp.searchsorted(sorted_cell, sorted_cell, side="left")  # (N,)
    rank = jnp.arange(n) - first
    overflow = jnp.sum((rank >= cap) & (sorted_cell < num_cells)).astype(jnp.int32)

    off = jnp.arange(-1, 2, dtype=jnp.int32)
    qx = cx[:, None, None] + off[None, :, None]  # (N, 3, 1)
    qy = cy[:, None, None] + off[None, None, :]  # (N, 1, 3)
    in_grid = (qx >= 0) & (qx < nx) & (qy >= 0) & (qy < ny)  # (N, 3, 3)
    query = jnp.where(in_grid, qy * nx + qx, -1).reshape(n, 9)  # (N, 9); -1 matches nothing
    start = jnp.searchsorted(sorted_cell, query, side="left")  # (N, 9)
    end = jnp.searchsorted(sorted_cell, query, side="right")  # (N, 9)
    count = jnp.where(in_grid.reshape(n, 9), jnp.minimum(end - start, cap), 0)  # (N, 9)

    slot = jnp.arange(cap, dtype=jnp.int32)
    valid = slot[None, None, :] < count[:, :, None]  # (N, 9, cap)
    idx = order[jnp.minimum(start[:, :, None] + slot[None, None, :], n - 1)]  # (N, 9, cap)
    idx = idx.reshape(n, 9 * cap)
    valid = valid.reshape(n, 9 * cap) & (idx != self_idx[:, None])
    idx = jnp.where(valid, idx, self_idx[:, None])
    return idx, valid, overflow


def static_float(x: Array | float) -> float | None:
    """``x`` as a float if it is a Python number, else ``None`` (traced or array-valued)."""
    if isinstance(x, (int, float)) and not isinstance(x, bool):
        return float(x)
    return None


def resolve_method(method: str, num_agents: int) -> str:
    """Maps ``"auto"`` to ``"allpairs"`` or ``"grid"`` by agent count; validates the name."""
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    if method == "auto":
        return "allpairs" if num_agents <= ALLPAIRS_MAX_AGENTS else "grid"
    return method


def resolve_cell_size(cell_size: float | None, reach: Array | float, what: str) -> float:
    """The grid cell size for a query reaching ``reach``: given, or ``reach`` itself if static.

    Raises:
        ValueError: when ``cell_size`` is missing and ``reach`` is traced, or smaller than a static
            ``reach`` (neighbours would be missed).
    """
    static_reach = static_float(reach)
    if cell_size is None:
        if static_reach is None:
            raise ValueError(
                f"the grid method needs a static cell_size >= {what} when {what} is traced"
            )
        return static_reach
    if static_reach is not None and cell_size < static_reach:
        raise ValueError(f"cell_size ({cell_size}) must be >= {what} ({static_reach})")
    return float(cell_size)


def _k_nearest(
    d2: Array, within: Array, cand: Array | None, k: int, radius: Array | float, overflow: Array
) -> Neighbours:
    """Top-``k`` of ``(N, C)`` squared distances where ``within``; ``cand``: column -> agent."""
    n, c = d2.shape
    self_idx = jnp.arange(n, dtype=jnp.int32)
    kk = min(k, c)
    # Squared distance orders like distance, so the sqrt is only taken on the k winners.
    neg = jnp.where(within, -d2, -jnp.inf)
    if kk == 1:
        # One neighbour: two plain max/min reductions (the first column holding the maximum, as
        # top_k breaks ties) instead of top_k, which XLA on CPU runs as a sort of every row.
        vals = jnp.max(neg, axis=1, keepdims=True)
        col_ids = jnp.arange(c, dtype=jnp.int32)[None, :]
        cols = jnp.min(jnp.where(neg == vals, col_ids, c - 1), axis=1, keepdims=True)
    else:
        vals, cols = jax.lax.top_k(neg, kk)  # (N, kk)
    valid = vals > -jnp.inf
    idx = cols.astype(jnp.int32) if cand is None else jnp.take_along_axis(cand, cols, axis=1)
    idx = jnp.where(valid, idx, self_idx[:, None])
    radius = jnp.asarray(radius, jnp.float32)
    dist = jnp.where(valid, jnp.sqrt(jnp.maximum(-vals, 0.0)), radius)
    if kk < k:
        pad = k - kk
        idx = jnp.concatenate([idx, jnp.broadcast_to(self_idx[:, None], (n, pad))], axis=1)
        valid = jnp.concatenate([valid, jnp.zeros((n, pad), bool)], axis=1)
        dist = jnp.concatenate([dist, jnp.broadcast_to(radius, (n, pad))], axis=1)
    count = jnp.sum(within, axis=1).astype(jnp.int32)
    return Neighbours(
        idx=idx, valid=valid, dist=dist.astype(jnp.float32), count=count, overflow=overflow
    )


def neighbours_within(
    pos: Array,
    alive: Array,
    radius: Array | float,
    k: int,
    *,
    world_size: tuple[float, float],
    cell_size: float | None = None,
    cap: int = 16,
    method: str = "auto",
) -> Neighbours:
    """The ``k`` nearest alive agents (excluding self) within ``radius`` of each agent.

    "Within" is inclusive (``dist <= radius``). Dead agents have no neighbours (``valid`` all False,
    ``count`` 0) and are nobody's neighbour. Ties in distance go to the lower agent index on the
    all-pairs path.

    Args:
        pos: ``(N, 2)`` positions.
        alive: ``(N,)`` bool.
        radius: query radius, scalar; may be traced.
        k: neighbours kept per agent, static. Slots beyond the available neighbours are invalid.
        world_size: ``(width, height)`` static floats, used by the grid.
        cell_size: grid cell size, static; must be >= ``radius``. Defaults to ``radius`` when that
            is a Python float; required when ``radius`` is traced and the grid is used. A traced
            radius larger than ``cell_size`` silently misses neighbours beyond ``cell_size``.
        cap: grid agents per cell, static; see :func:`grid_candidates` for overflow.
        method: ``"allpairs"`` (exact, ``O(N²)``), ``"grid"`` or ``"auto"`` (all-pairs for
            ``N <= 128``), static.

    Returns:
        :class:`Neighbours`. On the grid path ``count`` counts only candidates, so it is exact
        while ``overflow`` is 0.
    """
    n = pos.shape[0]
    x, y = pos[:, 0], pos[:, 1]
    r2 = jnp.asarray(radius, jnp.float32) ** 2
    if resolve_method(method, n) == "allpairs":
        dx = x[None, :] - x[:, None]  # (N, N)
        dy = y[None, :] - y[:, None]
        d2 = dx * dx + dy * dy
        within = alive[:, None] & alive[None, :] & ~jnp.eye(n, dtype=bool) & (d2 <= r2)
        return _k_nearest(d2, within, None, k, radius, jnp.zeros((), jnp.int32))
    cs = resolve_cell_size(cell_size, radius, "radius")
    cand, cand_valid, overflow = grid_candidates(
        pos, alive, cell_size=cs, world_size=world_size, cap=cap
    )  # (N, C)
    dx = x[cand] - x[:, None]  # (N, C)
    dy = y[cand] - y[:, None]
    d2 = dx * dx + dy * dy
    within = cand_valid & alive[:, None] & (d2 <= r2)
    return _k_nearest(d2, within, cand, k, radius, overflow)
