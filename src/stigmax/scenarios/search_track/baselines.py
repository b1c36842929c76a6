"""Scripted baselines for ``search-track-v0``: a greedy explorer-tracker and a coordinated sweep.

Both read only each drone's own observation plus what a drone knows by construction (grid size,
base cell, slot count, its own slot index). Their rules: ``docs/scenarios/search_track.md``.
``random`` (:class:`~stigmax.core.policy.RandomPolicy`) works here as for any env.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stigmax.core.env import MultiAgentEnv
from stigmax.core.policy import Policy, register_policy
from stigmax.scenarios.search_track.env import SearchTrackEnv
from stigmax.scenarios.search_track.types import ALLIES, MOVES, SEARCHED_TARGETS, SELF_BASE, TARGETS

Array = jax.Array

# _STEP_TO_MOVE[sx + 1, sy + 1]: the action index of the move (sx, sy), sx, sy in {−1, 0, 1}.
_STEP_TO_MOVE = np.zeros((3, 3), np.int32)
for _i, (_dx, _dy) in enumerate(MOVES):
    _STEP_TO_MOVE[_dx + 1, _dy + 1] = _i


def checked_env(env: MultiAgentEnv, name: str) -> SearchTrackEnv:
    """The unwrapped ``search-track-v0`` env, or a ValueError naming the policy and the env."""
    unwrapped = getattr(env, "unwrapped", env)
    if not isinstance(unwrapped, SearchTrackEnv):
        raise ValueError(
            f"policy {name!r} supports search-track-v0 only, got {getattr(env, 'env_id', env)!r}"
        )
    if env.observation_space().shape[-1] != unwrapped.obs_dim:
        raise ValueError(
            f"policy {name!r} needs the plain flattened (C, H, W) observation of search-track-v0 "
            "(unwrap observation wrappers first)"
        )
    return unwrapped


def own_cells(self_base: Array, base: tuple[int, int]) -> Array:
    """``(N, 2)`` int32 cells ``(x, y)`` of the drones, from their self_base maps ``(N, H, W)``.

    The map has ones at the drone's cell and at the base; the drone's cell is the marked cell that
    is not the base, or the base when no other is marked (the drone is on the base, or dead).
    """
    n, _, w = self_base.shape
    bx, by = base
    other = self_base.at[:, by, bx].set(0.0).reshape(n, -1)
    flat = jnp.argmax(other, axis=1)
    found = jnp.max(other, axis=1) > 0.5
    x = jnp.where(found, flat % w, bx)
    y = jnp.where(found, flat // w, by)
    return jnp.stack([x, y], axis=1).astype(jnp.int32)


def grid_distance(dx: Array, dy: Array, diagonal: bool) -> Array:
    """Steps between cells: Chebyshev with diagonal moves, Manhattan without."""
    dx, dy = jnp.abs(dx), jnp.abs(dy)
    return jnp.maximum(dx, dy) if diagonal else dx + dy


def step_toward(cell: Array, goal: Array, diagonal: bool) -> Array:
    """``(N,)`` int32 action moving each drone one cell from ``cell`` toward ``goal`` (both ``(N, 2)``).

    With 4 moves the drone moves along the axis of the larger difference (x on ties), which reduces
    the Manhattan distance by one; with diagonals it moves by the signs of both differences, which
    reduces the Chebyshev distance by one. At the goal it stays.
    """
    d = goal - cell
    sx, sy = jnp.sign(d[:, 0]), jnp.sign(d[:, 1])
    if not diagonal:
        along_x = jnp.abs(d[:, 0]) >= jnp.abs(d[:, 1])
        sx, sy = jnp.where(along_x, sx, 0), jnp.where(along_x, 0, sy)
    return jnp.asarray(_STEP_TO_MOVE)[sx + 1, sy + 1]


def _lexi_argmin(primary: Array, secondary: Array, valid: Array, tol: float) -> Array:
    """``(N,)`` flat index: smallest ``primary`` (within ``tol``) among ``valid`` cells, then the
    smallest ``secondary``, then the lowest index (``argmin`` returns the first)."""
    big = jnp.inf
    p = jnp.where(valid, primary, big)
    best = jnp.min(p, axis=1, keepdims=True)
    tied = valid & (p <= best + tol)
    return jnp.argmin(jnp.where(tied, secondary, big), axis=1)


class _SearchPolicy(Policy):
    """Shared plumbing: the env check, the grid constants and the observation decoding."""

    def __init__(self, env: MultiAgentEnv) -> None:
        super().__init__(env)
        self.search_env = checked_env(env, self.name)
        self.grid = int(self.search_env.config.grid_size)
        self.diagonal = bool(self.search_env.config.diagonal_moves)
        self.base = (int(self.search_env.base[0]), int(self.search_env.base[1]))
        self.sensor_radius = float(self.search_env.default_params.target_sensor_radius)

    def maps(self, obs: Array) -> Array:
        """``(N, C, H, W)``: the observation unflattened (channel-major)."""
        return obs.reshape(obs.shape[0], *self.search_env.obs_shape_chw)


class GreedySearchPolicy(_SearchPolicy):
    """``search_greedy``: track a fresh nearby target, else explore the least recently searched cell.

    Track the freshest detected target cell when its channel-1 value exceeds ``track_threshold``
    (default ``exp(−5 / map_decay_tau)``), it lies within ``track_radius`` (default twice the
    target sensor's reach) and no freshly seen ally (channel 3 ≥ ``ally_fresh``) is strictly
    nearer to it; otherwise head for the smallest channel-0 value (ties within ``tolerance``, then
    nearest, then lowest flat index), with ``partition`` only in the drone's own Voronoi region.
    Distances are Manhattan (Chebyshev with ``diagonal_moves``).
    """

    name = "search_greedy"

    def __init__(
        self,
        env: MultiAgentEnv,
        *,
        track_threshold: float | None = None,
        track_radius: float | None = None,
        ally_fresh: float = 0.95,
        tolerance: float = 0.0,
        partition: bool = True,
    ) -> None:
        super().__init__(env)
        tau = float(self.search_env.default_params.map_decay_tau)
        self.track_threshold = (
            math.exp(-5.0 / tau) if track_threshold is None else float(track_threshold)
        )
        self.track_radius = (
            2.0 * self.sensor_radius if track_radius is None else float(track_radius)
        )
        self.ally_fresh = float(ally_fresh)
        self.tolerance = float(tolerance)
        self.partition = bool(partition)
        if self.tolerance < 0.0:
            raise ValueError(f"search_greedy tolerance = {tolerance} is not allowed; allowed: >= 0")

    def act(self, key: Array, obs: Array, carry: Any) -> tuple[Array, Any]:
        m = self.maps(obs)
        n, g = obs.shape[0], self.grid
        cell = own_cells(m[:, SELF_BASE], self.base)  # (N, 2)
        ys, xs = jnp.meshgrid(jnp.arange(g), jnp.arange(g), indexing="ij")
        xs, ys = xs.reshape(-1), ys.reshape(-1)  # (HW,) flat cell coordinates
        dist = grid_distance(
            xs[None] - cell[:, 0, None], ys[None] - cell[:, 1, None], self.diagonal
        ).astype(jnp.float32)  # (N, HW)

        # Fresh allies: the up to N − 1 strongest channel-3 cells that were seen this step.
        allies = m[:, ALLIES].reshape(n, -1)
        k = max(self.search_env.num_agents - 1, 1)
        a_val, a_idx = jax.lax.top_k(allies, k)  # (N, k)
        a_ok = a_val >= self.ally_fresh
        ax, ay = a_idx % g, a_idx // g
        ally_dist = grid_distance(
            xs[None, None] - ax[..., None], ys[None, None] - ay[..., None], self.diagonal
        )  # (N, k, HW)
        ally_dist = jnp.min(jnp.where(a_ok[..., None], ally_dist, jnp.inf), axis=1)  # (N, HW)
        mine = dist <= ally_dist

        # Track: the freshest target cell, if fresh, near and not nearer to an ally.
        targets = m[:, TARGETS].reshape(n, -1)
        all_cells = jnp.ones_like(mine)
        t_idx = _lexi_argmin(-targets, dist, all_cells, 0.0)
        t_val = jnp.take_along_axis(targets, t_idx[:, None], axis=1)[:, 0]
        t_dist = jnp.take_along_axis(dist, t_idx[:, None], axis=1)[:, 0]
        t_mine = jnp.take_along_axis(mine, t_idx[:, None], axis=1)[:, 0]
        track = (t_val > self.track_threshold) & (t_dist <= self.track_radius) & t_mine

        # Explore: the least recently searched cell of the drone's region, nearest first.
        searched = m[:, SEARCHED_TARGETS].reshape(n, -1)
        region = mine if self.partition else all_cells
        e_idx = _lexi_argmin(searched, dist, region, self.tolerance)

        goal_idx = jnp.where(track, t_idx, e_idx)
        goal = jnp.stack([goal_idx % g, goal_idx // g], axis=1).astype(jnp.int32)
        return step_toward(cell, goal, self.diagonal), carry


def sweep_waypoints(
    grid: int, num_strips: int, spacing: int, margin: int
) -> tuple[np.ndarray, np.ndarray]:
    """The lawnmower waypoints of every strip: ``(S, 2R, 2)`` int32 cells ``(x, y)`` and ``(S,)``
    their count (the same, 2R, for every strip; R rows).

    Strip i spans columns ``[floor(i·g/S), floor((i+1)·g/S) − 1]``; rows start ``margin`` cells from
    the bottom, step ``spacing`` and end ``margin`` cells from the top; row ends sit ``margin``
    cells inside the strip (less when the strip is narrower than ``2·margin + 1``), so the sensor
    discs reach the edges. Rows alternate direction: left→right, right→left, ….
    """
    lo_y = min(margin, (grid - 1) // 2)
    hi_y = grid - 1 - lo_y
    rows = list(range(lo_y, hi_y + 1, max(spacing, 1)))
    if rows[-1] != hi_y:
        rows.append(hi_y)
    wps = np.zeros((num_strips, 2 * len(rows), 2), np.int32)
    for i in range(num_strips):
        x0 = (i * grid) // num_strips
        x1 = max(((i + 1) * grid) // num_strips - 1, x0)
        inset = min(margin, (x1 - x0) // 2)
        left, right = x0 + inset, x1 - inset
        for r, y in enumerate(rows):
            a, b = (left, right) if r % 2 == 0 else (right, left)
            wps[i, 2 * r] = (a, y)
            wps[i, 2 * r + 1] = (b, y)
    return wps, np.full((num_strips,), 2 * len(rows), np.int32)


def ping_pong(count: Array, length: int) -> Array:
    """Waypoint index after ``count`` waypoints reached: 0, 1, …, L−1, L−2, …, 1, 0, 1, …"""
    if length <= 1:
        return jnp.zeros_like(count)
    period = 2 * length - 2
    c = jnp.mod(count, period)
    return jnp.where(c < length, c, period - c)


class SweepPolicy(_SearchPolicy):
    """``search_sweep``: slot i sweeps vertical strip i of N boustrophedon, ping-pong.

    Rows ``spacing`` apart (default ``2·floor(√(r² − m²)) + 1``), ``margin`` ``m`` inside the
    grid and strip edges (default ``floor(r / √2)``), r the target sensor radius; the carry is the
    number of waypoints reached per drone. Nothing is communicated.
    """

    name = "search_sweep"

    def __init__(
        self, env: MultiAgentEnv, *, spacing: int | None = None, margin: int | None = None
    ) -> None:
        super().__init__(env)
        r = self.sensor_radius
        self.margin = math.floor(r / math.sqrt(2.0)) if margin is None else int(margin)
        reach = math.floor(math.sqrt(max(r * r - self.margin**2, 0.0)))
        self.spacing = 2 * reach + 1 if spacing is None else int(spacing)
        if self.spacing < 1 or self.margin < 0:
            raise ValueError(
                f"search_sweep spacing = {self.spacing}, margin = {self.margin} are not allowed; "
                "allowed: spacing >= 1, margin >= 0"
            )
        n = self.search_env.num_agents
        wps, counts = sweep_waypoints(self.grid, n, self.spacing, self.margin)
        self.waypoints = wps  # (N, L, 2) numpy: a compile-time constant
        self.length = int(counts[0])

    def init_carry(self, num_agents: int) -> Array:
        """Waypoints reached so far, per drone: zeros (each starts at its strip's first waypoint)."""
        return jnp.zeros((num_agents,), jnp.int32)

    def waypoint(self, count: Array) -> Array:
        """``(N, 2)`` the current waypoint of every slot after ``count`` ``(N,)`` waypoints."""
        idx = ping_pong(count, self.length)
        return jnp.asarray(self.waypoints)[jnp.arange(count.shape[0]), idx]

    def act(self, key: Array, obs: Array, carry: Array) -> tuple[Array, Array]:
        m = self.maps(obs)
        cell = own_cells(m[:, SELF_BASE], self.base)
        count = carry
        # Advance past every waypoint the drone stands on (twice: row ends may coincide).
        for _ in range(2):
            reached = jnp.all(cell == self.waypoint(count), axis=1)
            count = count + reached.astype(jnp.int32)
        return step_toward(cell, self.waypoint(count), self.diagonal), count


register_policy(GreedySearchPolicy.name, GreedySearchPolicy)
register_policy(SweepPolicy.name, SweepPolicy)

__all__ = [
    "GreedySearchPolicy",
    "SweepPolicy",
    "checked_env",
    "own_cells",
    "ping_pong",
    "step_toward",
    "sweep_waypoints",
]
