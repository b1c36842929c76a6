"""Geodesic navigation on a static map: shortest paths around buildings, looked up in ``O(1)``.

A scenario whose obstacles never move (the buildings of a city block) can route every robot along
the shortest obstacle-free path instead of a straight line that runs into a wall. The map is cut
into square cells; a cell is free when its centre keeps ``clearance`` from every obstacle and
wall. All-pairs shortest path lengths over the 8-connected free cells (diagonal steps only where
both side cells are free, so no path cuts a building's corner) are computed once, in numpy and
SciPy, when the env is built; inside ``jit`` a query is a handful of gathers:

* :func:`geodesic`: for each point and goal, the path length and the unit direction of its first
  leg, towards the neighbouring cell (or the goal itself, in the goal's cell) that minimizes
  ``|point − centre(n)| + dist(n, goal)``.

The table holds ``C²`` float32 for ``C`` cells (``C = 784`` for a 42 m block at 1.5 m cells: 2.5 MB),
so this suits maps of up to a few thousand cells; larger ones need a coarser grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

Array = jax.Array

UNREACHABLE = 1e6
"""Path length reported between cells with no free path (or from a blocked cell)."""

_OFFSETS = np.array(
    [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)], np.int32
)


def rect_clearance(centres: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Distance from each ``(P, 2)`` point to the nearest ``(M, 4)`` rectangle (0 inside)."""
    if rects.shape[0] == 0:
        return np.full(centres.shape[0], np.inf)
    qx = np.maximum(
        rects[None, :, 0] - centres[:, None, 0], centres[:, None, 0] - rects[None, :, 2]
    )
    qy = np.maximum(
        rects[None, :, 1] - centres[:, None, 1], centres[:, None, 1] - rects[None, :, 3]
    )
    out = np.sqrt(np.maximum(qx, 0.0) ** 2 + np.maximum(qy, 0.0) ** 2)
    return out.min(axis=1)


@dataclass(frozen=True)
class NavGrid:
    """A static map's free cells and all-pairs path lengths (build with :func:`build_nav_grid`)."""

    cell: float  # side of a cell, m
    shape: tuple[int, int]  # (rows along y, columns along x)
    free: np.ndarray  # (H, W) bool
    centres: np.ndarray  # (H*W, 2) float32 cell centres, row-major (index = row * W + col)
    dist: np.ndarray  # (C, C) float32 path lengths in m; UNREACHABLE where no path

    @property
    def num_cells(self) -> int:
        """``H * W``."""
        return self.shape[0] * self.shape[1]

    @property
    def free_cells(self) -> np.ndarray:
        """Indices of the free cells, ascending."""
        return np.flatnonzero(self.free.reshape(-1)).astype(np.int32)


def build_nav_grid(
    width: float,
    height: float,
    cell: float,
    rects: np.ndarray,
    clearance: float,
    cost: np.ndarray | None = None,
) -> NavGrid:
    """Free cells of a ``width × height`` map with rectangular obstacles, and their path lengths.

    Args:
        width: map extent along x, m.
        height: map extent along y, m.
        cell: cell side, m (> 0).
        rects: ``(M, 4)`` obstacles ``x_min, y_min, x_max, y_max``.
        clearance: a cell is free when its centre is at least this far from every obstacle and wall.
        cost: optional ``(H, W)`` per-cell cost factors ``>= 1`` (e.g. a road a robot should cross
            rather than follow): a step costs its length times the mean factor of its two cells,
            so path lengths are in weighted metres. Default 1 everywhere.

    Raises:
        ValueError: if ``cell`` is not positive or no cell is free.
    """
    if not cell > 0:
        raise ValueError(f"build_nav_grid: 'cell' must be > 0 m, got {cell}")
    cols, rows = max(1, round(width / cell)), max(1, round(height / cell))
    xs = (np.arange(cols) + 0.5) * (width / cols)
    ys = (np.arange(rows) + 0.5) * (height / rows)
    cx, cy = np.meshgrid(xs, ys)  # (H, W)
    centres = np.stack([cx.reshape(-1), cy.reshape(-1)], axis=-1).astype(np.float32)
    walls = np.minimum(
        np.minimum(centres[:, 0], width - centres[:, 0]),
        np.minimum(centres[:, 1], height - centres[:, 1]),
    )
    clear = np.minimum(rect_clearance(centres, np.asarray(rects, np.float64).reshape(-1, 4)), walls)
    # A centre inside an obstacle (clearance 0) is never free, whatever ``clearance`` asks for.
    free = ((clear >= clearance) & (clear > 0)).reshape(rows, cols)
    if not free.any():
        raise ValueError(
            f"build_nav_grid: no free cell at clearance {clearance} m (cell {cell} m); "
            "lower the clearance or the obstacle sizes"
        )
    n = rows * cols
    factor = np.ones((rows, cols)) if cost is None else np.asarray(cost, np.float64)
    if factor.shape != (rows, cols) or not np.all(factor >= 1.0):
        raise ValueError(
            f"build_nav_grid: 'cost' must be an array of shape {(rows, cols)} with values >= 1, "
            f"got shape {factor.shape} and minimum {factor.min() if factor.size else None}"
        )
    src, dst, cost_list = [], [], []
    step = width / cols
    for dr, dc in _OFFSETS[1:]:
        r0, r1 = max(0, -dr), rows - max(0, dr)
        c0, c1 = max(0, -dc), cols - max(0, dc)
        rr, cc = np.meshgrid(np.arange(r0, r1), np.arange(c0, c1), indexing="ij")
        ok = free[rr, cc] & free[rr + dr, cc + dc]
        if dr and dc:  # no corner cutting: both side cells must be free too
            ok &= free[rr + dr, cc] & free[rr, cc + dc]
        src.append((rr * cols + cc)[ok])
        dst.append(((rr + dr) * cols + cc + dc)[ok])
        length = step * (np.sqrt(2.0) if dr and dc else 1.0)
        mean = (factor[rr, cc] + factor[rr + dr, cc + dc])[ok] / 2.0
        cost_list.append(length * mean)
    graph = csr_matrix(
        (np.concatenate(cost_list), (np.concatenate(src), np.concatenate(dst))), (n, n)
    )
    dist = shortest_path(graph, method="D", directed=False)
    dist = np.where(np.isfinite(dist), dist, UNREACHABLE).astype(np.float32)
    blocked = ~free.reshape(-1)
    dist[blocked, :] = UNREACHABLE
    dist[:, blocked] = UNREACHABLE
    np.fill_diagonal(dist, np.where(blocked, UNREACHABLE, 0.0))
    return NavGrid(cell=float(step), shape=(rows, cols), free=free, centres=centres, dist=dist)


def cell_index(nav: NavGrid, points: Array) -> Array:
    """The cell containing each ``(..., 2)`` point (clipped to the map): ``(...)`` int32."""
    rows, cols = nav.shape
    col = jnp.clip(jnp.floor(points[..., 0] / nav.cell).astype(jnp.int32), 0, cols - 1)
    row = jnp.clip(jnp.floor(points[..., 1] / nav.cell).astype(jnp.int32), 0, rows - 1)
    return row * cols + col


def geodesic(
    nav: NavGrid, dist: Array, points: Array, goals: Array, goal_cells: Array | None = None
) -> tuple[Array, Array]:
    """Path length and first-leg direction from each point to its goal.

    Args:
        nav: the grid (its static shape and cell size).
        dist: ``nav.dist`` as a device array, passed in so one copy serves every call.
        points: ``(P, 2)`` positions.
        goals: ``(P, 2)`` goal positions (one per point).
        goal_cells: ``(P,)`` the goals' cells, if known; default ``cell_index(goals)``.

    Returns:
        ``(length (P,), direction (P, 2))``: length in m (``UNREACHABLE`` without a path); the unit
        direction towards the best neighbouring cell's centre, or straight at the goal once the
        point is in the goal's cell (zero when it is on the goal).
    """
    rows, cols = nav.shape
    centres = jnp.asarray(nav.centres)
    c = cell_index(nav, points)  # (P,)
    g = cell_index(nav, goals) if goal_cells is None else goal_cells
    r, col = c // cols, c % cols
    # The nine candidates one at a time, ``(P,)`` arrays each, with a running minimum and argmin
    # (the first minimum wins, as ``argmin``'s): the same floats as stacking them to ``(P, 9)``
    # and reducing, without XLA CPU's slow reductions over a small last axis.
    length = best_score = best_vec = None
    for k, (ox, oy) in enumerate(_OFFSETS.tolist()):
        nr, nc = r + oy, col + ox
        inside = (nr >= 0) & (nr < rows) & (nc >= 0) & (nc < cols)
        nb = jnp.clip(nr, 0, rows - 1) * cols + jnp.clip(nc, 0, cols - 1)
        to_centre = centres[nb] - points  # (P, 2)
        leg = jnp.sqrt(jnp.sum(to_centre**2, -1))
        total = jnp.where(inside, leg + dist[nb, g], 2 * UNREACHABLE)
        # On a cell centre the own cell ties with the best neighbour (leg 0 + one step more) and
        # would win with a zero direction: it loses ties (some neighbour is never longer).
        score = total + 1e-3 if k == 0 else total
        if length is None:
            length, best_score, best_vec = total, score, to_centre
        else:
            length = jnp.minimum(length, total)
            better = score < best_score
            best_score = jnp.where(better, score, best_score)
            best_vec = jnp.where(better[:, None], to_centre, best_vec)
    to_goal = goals - points
    goal_len = jnp.sqrt(jnp.sum(to_goal**2, -1))
    here = c == g
    vec = jnp.where(here[:, None], to_goal, best_vec)
    norm = jnp.sqrt(jnp.sum(vec**2, -1, keepdims=True))
    direction = jnp.where(norm > 1e-6, vec / jnp.maximum(norm, 1e-6), 0.0)
    length = jnp.where(here, goal_len, jnp.minimum(length, UNREACHABLE))
    return length, direction
