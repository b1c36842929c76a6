"""Grid fields in 2-D and 3-D with any number of channels: the stigmergy primitive.

A field is a plain array ``grid`` of shape ``(C, H, W)`` (2-D) or ``(C, D, H, W)`` (3-D) covering the
box ``[0, W·cell) × [0, H·cell) (× [0, D·cell))``. Point coordinates are ``(x, y[, z])``: ``x`` indexes the
last axis, ``y`` the one before, ``z`` the one before that. Cell ``i`` covers ``[i·cell, (i+1)·cell)``
and its centre is at ``(i + 0.5)·cell``.

Operations, all pure and jittable:

* :func:`deposit` — add amounts at continuous positions (bilinear splatting, or nearest cell), as one
  scatter-add of all corner weights into a zero grid. (A separable one-hot contraction, suggested by
  PERFORMANCE.md, measured 4x slower here at 32 agents on a 64x64 grid, so the scatter stays.)
* :func:`evaporate` — exponential decay.
* :func:`diffuse` — explicit flux-form diffusion between face neighbours. Every unit that leaves a cell
  enters its neighbour, so total mass is conserved exactly up to rounding; closed cells (walls,
  obstacles: ``open_mask`` False) exchange nothing, and the grid border is a no-flux wall.
* :func:`sample_points` — bilinear reads at points; :func:`sample_patch` — square/cubic patches of cells.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array


def _spatial_shape(grid: Array) -> tuple[int, ...]:
    if grid.ndim not in (3, 4):
        raise ValueError(f"field grid must be (C, H, W) or (C, D, H, W), got shape {grid.shape}")
    return tuple(grid.shape[1:])


def _corners(
    points: Array, spatial: tuple[int, ...], cell_size: Array | float, mode: str
) -> tuple[Array, Array]:
    """Flat cell indices and weights of the cells each point writes to, corner-major.

    Bilinear: the 2^d cells whose centres surround the point, weights summing to 1 (at the border,
    out-of-grid corners are clamped onto the edge cell, so nothing deposited is lost). Nearest: the
    one cell containing the point, weight 1.
    """
    d = len(spatial)
    strides = [int(np.prod(spatial[k + 1 :])) for k in range(d)]
    if mode == "nearest":
        flat = jnp.zeros(points.shape[:1], jnp.int32)
        for k in range(d):
            idx = jnp.floor(points[:, d - 1 - k] / cell_size).astype(jnp.int32)
            flat = flat + jnp.clip(idx, 0, spatial[k] - 1) * strides[k]
        return flat, jnp.ones(points.shape[:1], jnp.float32)
    if mode != "bilinear":
        raise ValueError(f"field mode {mode!r} not allowed; allowed: 'bilinear', 'nearest'")
    lows, fracs = [], []
    for k in range(d):
        u = points[:, d - 1 - k] / cell_size - 0.5
        i0 = jnp.floor(u)
        fracs.append((u - i0).astype(jnp.float32))
        lows.append(i0.astype(jnp.int32))
    flats, weights = [], []
    for corner in range(2**d):
        flat = jnp.zeros(points.shape[:1], jnp.int32)
        w = jnp.ones(points.shape[:1], jnp.float32)
        for k in range(d):
            bit = (corner >> k) & 1
            flat = flat + jnp.clip(lows[k] + bit, 0, spatial[k] - 1) * strides[k]
            w = w * (fracs[k] if bit else 1.0 - fracs[k])
        flats.append(flat)
        weights.append(w)
    return jnp.concatenate(flats), jnp.concatenate(weights)


def deposit(
    grid: Array,
    points: Array,
    amounts: Array,
    cell_size: Array | float,
    *,
    mode: str = "bilinear",
    open_mask: Array | None = None,
) -> Array:
    """Adds ``amounts`` at continuous ``points``.

    Args:
        grid: ``(C, *spatial)`` field.
        points: ``(N, d)`` coordinates ``(x, y[, z])``; points outside are clamped to the border cells.
        amounts: ``(N, C)`` per channel, or ``(N,)`` for channel 0 of a one-channel grid.
        cell_size: side of a cell in world units.
        mode: ``"bilinear"`` (mass split over the 2^d nearest centres) or ``"nearest"``.
        open_mask: optional ``(*spatial)`` bool; deposits landing in closed cells are discarded
            (pheromone cannot be laid inside an obstacle).

    Returns:
        The new grid. Total mass grows by exactly ``amounts.sum()`` when every target cell is open.
    """
    spatial = _spatial_shape(grid)
    d = len(spatial)
    if points.shape[-1] != d:
        raise ValueError(f"points have {points.shape[-1]} coordinates, the field is {d}-D")
    if amounts.ndim == 1:
        amounts = amounts[:, None]
    if amounts.shape[-1] != grid.shape[0]:
        raise ValueError(
            f"amounts have {amounts.shape[-1]} channels, the field has {grid.shape[0]}"
        )
    flat, weights = _corners(points, spatial, cell_size, mode)  # (K·N,), (K·N,)
    corners = flat.shape[0] // points.shape[0]
    if open_mask is not None:
        weights = weights * open_mask.reshape(-1)[flat].astype(jnp.float32)
    updates = jnp.tile(amounts.astype(jnp.float32).T, (1, corners)) * weights[None, :]
    # Scatter straight into the grid: no zero grid to build and add (a full extra pass each).
    flat_grid = grid.reshape(grid.shape[0], -1)
    return flat_grid.at[:, flat].add(updates).reshape(grid.shape)


def evaporate(grid: Array, rate: Array | float) -> Array:
    """Exponential decay: every cell loses the fraction ``rate`` (0 = none, 1 = all)."""
    return grid * (1.0 - rate)


def diffuse(grid: Array, rate: Array | float, open_mask: Array | None = None) -> Array:
    """One explicit diffusion step between face-adjacent cells (5-point stencil in 2-D, 7 in 3-D).

    The flux from cell ``i`` to its neighbour ``j`` is ``rate · (g_i − g_j)``, applied only when both
    are open. Stable (no negative values) for ``rate <= 1 / (2·d)``: 0.25 in 2-D, 1/6 in 3-D.

    Args:
        grid: ``(C, *spatial)`` field.
        rate: diffusion coefficient per step.
        open_mask: optional ``(*spatial)`` bool of cells that hold and pass on the field.

    Returns:
        The diffused grid; its total equals the input's up to float rounding.
    """
    spatial = _spatial_shape(grid)
    open_f = None if open_mask is None else open_mask.astype(grid.dtype)[None]
    change = jnp.zeros_like(grid)
    for k in range(len(spatial)):
        axis = k + 1
        size = spatial[k]
        # Neighbour values with the edge repeated: the difference is 0 across the grid border, so
        # the border is a no-flux wall without padding passes. One fused elementwise expression.
        after = jnp.concatenate(
            [
                jax.lax.slice_in_dim(grid, 1, size, axis=axis),
                jax.lax.slice_in_dim(grid, size - 1, size, axis=axis),
            ],
            axis=axis,
        )
        before = jnp.concatenate(
            [
                jax.lax.slice_in_dim(grid, 0, 1, axis=axis),
                jax.lax.slice_in_dim(grid, 0, size - 1, axis=axis),
            ],
            axis=axis,
        )
        if open_f is None:
            change = change + (after - grid) + (before - grid)
        else:
            open_after = jnp.concatenate(
                [
                    jax.lax.slice_in_dim(open_f, 1, size, axis=axis),
                    jnp.zeros_like(jax.lax.slice_in_dim(open_f, 0, 1, axis=axis)),
                ],
                axis=axis,
            )
            open_before = jnp.concatenate(
                [
                    jnp.zeros_like(jax.lax.slice_in_dim(open_f, 0, 1, axis=axis)),
                    jax.lax.slice_in_dim(open_f, 0, size - 1, axis=axis),
                ],
                axis=axis,
            )
            change = change + open_f * (open_after * (after - grid) + open_before * (before - grid))
    return grid + rate * change


def sample_points(grid: Array, points: Array, cell_size: Array | float) -> Array:
    """Bilinear (trilinear in 3-D) reads at ``points``: ``(N, C)``.

    Between cell centres the value is interpolated; beyond the outermost centres it is the edge
    cell's value. The same corner cells and weights as :func:`deposit`, so reading is the adjoint
    of writing.
    """
    spatial = _spatial_shape(grid)
    flat, weights = _corners(points, spatial, cell_size, "bilinear")  # (K·N,)
    vals = grid.reshape(grid.shape[0], -1)[:, flat] * weights[None, :]  # (C, K·N)
    corners = flat.shape[0] // points.shape[0]
    return jnp.sum(vals.reshape(grid.shape[0], corners, -1), axis=1).T


def point_to_cell(points: Array, cell_size: Array | float, spatial: tuple[int, ...]) -> Array:
    """Integer cell index of each point, ``(N, d)`` in grid-axis order, clamped to the grid."""
    d = len(spatial)
    cols = [
        jnp.clip(jnp.floor(points[:, d - 1 - k] / cell_size).astype(jnp.int32), 0, spatial[k] - 1)
        for k in range(d)
    ]
    return jnp.stack(cols, axis=-1)


def sample_patch(grid: Array, points: Array, cell_size: Array | float, size: int) -> Array:
    """The ``size``-wide patch of cells centred on each point's cell: ``(N, C, *[size]*d)``.

    Cells outside the grid read 0. ``size`` must be odd so the patch has a centre cell.
    """
    if size % 2 != 1:
        raise ValueError(f"patch size must be odd, got {size}")
    spatial = _spatial_shape(grid)
    d = len(spatial)
    half = size // 2
    centre = point_to_cell(points, cell_size, spatial)  # (N, d)
    offsets = jnp.arange(-half, half + 1)
    grids = jnp.meshgrid(*([offsets] * d), indexing="ij")  # d arrays of (size,)*d
    idx = [centre[:, k].reshape((-1,) + (1,) * d) + grids[k][None] for k in range(d)]
    inside = jnp.ones(idx[0].shape, bool)
    for k in range(d):
        inside = inside & (idx[k] >= 0) & (idx[k] < spatial[k])
    clipped = [jnp.clip(idx[k], 0, spatial[k] - 1) for k in range(d)]
    vals = grid[(slice(None), *clipped)]  # (C, N, *size)
    vals = jnp.where(inside[None], vals, 0.0)
    return jnp.moveaxis(vals, 0, 1)


def total_mass(grid: Array) -> Array:
    """Sum over all cells, per channel: ``(C,)``."""
    return jnp.sum(grid.reshape(grid.shape[0], -1), axis=1)


def cell_mask_from_obstacles(
    spatial: tuple[int, int], cell_size: float, distance_fn, *, clearance: float = 0.0
) -> Array:
    """Open-cell mask for a 2-D grid: a cell is open when its centre is outside every obstacle.

    Args:
        spatial: ``(H, W)``.
        cell_size: cell side.
        distance_fn: maps ``(P, 2)`` points to signed obstacle distances ``(P,)``, e.g.
            ``lambda p: arena.obstacle_distance(p, obstacles)``.
        clearance: cells whose centre is closer than this to an obstacle count as closed too.
    """
    h, w = spatial
    ys, xs = jnp.meshgrid(
        (jnp.arange(h) + 0.5) * cell_size, (jnp.arange(w) + 0.5) * cell_size, indexing="ij"
    )
    centres = jnp.stack([xs.ravel(), ys.ravel()], axis=-1)
    return (distance_fn(centres) > clearance).reshape(h, w)
