"""``flocking-v0``'s dynamics: drifting obstacles, the waypoint-flying leader, the followers' point-mass
motion and their contacts. Pure functions on arrays, applied in this order by the env's step."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from stigmax.core import arena, kinematics
from stigmax.core.collisions import resolve_agent_collisions
from stigmax.scenarios.flocking.geometry import drone_distances, unit
from stigmax.scenarios.flocking.types import CONTACT_TOL, EPS, FlockingParams, FlockingState

Array = jax.Array


class Leader(NamedTuple):
    """The leader after one step."""

    pos: Array  # (2,)
    vel: Array  # (2,) units/s, as actually moved
    waypoint: Array  # (2,)
    waypoint_time: Array  # () int32 steps on the current waypoint
    reached: Array  # () bool, the waypoint was reached this step


class Followers(NamedTuple):
    """The followers after moving and resolving contacts: ``(N, 2)`` and ``(N,)`` bool."""

    pos: Array
    vel: Array  # zero for a drone that touched anything (a crash) and for dead slots
    touching: Array  # any contact this step
    hit_drone: Array
    hit_obstacle: Array
    hit_wall: Array


def move_obstacles(
    obstacles: arena.Obstacles,
    circle_dir: Array,
    rect_dir: Array,
    step: Array,
    size: float,
) -> tuple[arena.Obstacles, Array, Array]:
    """Drifts every obstacle by ``step`` units along its direction, bouncing off the walls."""
    c = obstacles.circles
    if c.shape[0]:
        r = c[:, 2:3]
        xy = c[:, :2] + circle_dir * step
        low, high = xy < r, xy > size - r
        circle_dir = jnp.where(
            low, jnp.abs(circle_dir), jnp.where(high, -jnp.abs(circle_dir), circle_dir)
        )
        xy = jnp.clip(xy, r, size - r)
        obstacles = obstacles.replace(circles=jnp.concatenate([xy, r], axis=1))
    rc = obstacles.rects
    if rc.shape[0]:
        lo, hi = rc[:, :2] + rect_dir * step, rc[:, 2:] + rect_dir * step
        extent = hi - lo
        low, high = lo < 0.0, hi > size
        rect_dir = jnp.where(low, jnp.abs(rect_dir), jnp.where(high, -jnp.abs(rect_dir), rect_dir))
        lo = jnp.clip(lo, 0.0, size - extent)
        obstacles = obstacles.replace(rects=jnp.concatenate([lo, lo + extent], axis=1))
    return obstacles, circle_dir, rect_dir


def leader_avoidance(
    pos: Array, goal_dir: Array, obstacles: arena.Obstacles, size: float, params: FlockingParams
) -> Array:
    """The leader's repulsion ``Σ w_k (n_k + t_k)`` from obstacles and walls, ``(2,)``.

    ``w_k = max(0, 1 − s_k / range)`` for clearance ``s_k`` (surface distance minus the drone radius),
    ``n_k`` the outward normal, ``t_k`` the tangent on the side of the goal (none for walls).
    """
    rng = params.leader_avoid_range
    r = params.drone_radius
    normals, weights = [], []
    if obstacles.circles.shape[0]:
        c = obstacles.circles
        vec = pos[None] - c[:, :2]
        d = jnp.sqrt(jnp.sum(vec**2, -1))
        n = jnp.where((d > EPS)[:, None], vec / jnp.maximum(d, EPS)[:, None], jnp.array([1.0, 0.0]))
        s = d - c[:, 2] - r
        normals.append(n)
        weights.append(jnp.where(obstacles.circle_active, jnp.maximum(0.0, 1.0 - s / rng), 0.0))
    if obstacles.rects.shape[0]:
        rc = obstacles.rects
        q = jnp.clip(pos[None], rc[:, :2], rc[:, 2:])
        vec = pos[None] - q
        d = jnp.sqrt(jnp.sum(vec**2, -1))
        centre = 0.5 * (rc[:, :2] + rc[:, 2:])
        n = jnp.where(
            (d > EPS)[:, None], vec / jnp.maximum(d, EPS)[:, None], unit(pos[None] - centre)
        )
        s = d - r
        normals.append(n)
        weights.append(jnp.where(obstacles.rect_active, jnp.maximum(0.0, 1.0 - s / rng), 0.0))
    rep = jnp.zeros((2,), jnp.float32)
    if normals:
        n = jnp.concatenate(normals)
        w = jnp.concatenate(weights)
        t = jnp.stack([-n[:, 1], n[:, 0]], -1)
        side = jnp.where(t @ goal_dir >= 0.0, 1.0, -1.0)
        rep = rep + jnp.sum(w[:, None] * (n + side[:, None] * t), axis=0)
    walls = jnp.stack([pos[0] - r, size - pos[0] - r, pos[1] - r, size - pos[1] - r])
    wall_n = jnp.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    w_wall = jnp.maximum(0.0, 1.0 - walls / rng)
    return rep + jnp.sum(w_wall[:, None] * wall_n, axis=0)


def draw_waypoint(
    key: Array, obstacles: arena.Obstacles, params: FlockingParams, size: float
) -> Array:
    """A waypoint ``(2,)`` inset by ``waypoint_margin``, clear of obstacles by ``leader_avoid_range``."""
    m = params.waypoint_margin
    region = jnp.array([m, m, size - m, size - m], jnp.float32)
    wp, _ = arena.spawn_discs(
        key,
        1,
        params.drone_radius,
        region,
        obstacles,
        size,
        size,
        gap=params.leader_avoid_range,
        tries=8,
    )
    return wp[0]


def move_leader(
    key: Array,
    state: FlockingState,
    obstacles: arena.Obstacles,
    params: FlockingParams,
    size: float,
) -> Leader:
    """Flies the leader towards its waypoint around obstacles; a new waypoint when reached or stale."""
    pos, wp = state.leader_pos, state.waypoint
    to_goal = wp - pos
    goal_dir = unit(to_goal[None])[0]
    steer = goal_dir + params.leader_avoid_gain * leader_avoidance(
        pos, goal_dir, obstacles, size, params
    )
    direction = jnp.where(jnp.sum(steer**2) > EPS, unit(steer[None])[0], goal_dir)
    speed = jnp.where(params.leader_stationary, 0.0, params.leader_speed)
    # Never overshoot the waypoint (a long dt would make the leader oscillate around it).
    travel = jnp.minimum(speed * params.dt, jnp.sqrt(jnp.sum(to_goal**2)))
    moved = pos + direction * travel
    moved, _, _ = arena.push_out(moved[None], params.drone_radius, obstacles, size, size)
    new_pos = jnp.where(params.leader_stationary, pos, moved[0])
    vel = (new_pos - pos) / params.dt
    reached = (jnp.sum((wp - new_pos) ** 2) < params.waypoint_radius**2) & ~jnp.asarray(
        params.leader_stationary
    )
    renew = reached | (state.waypoint_time + 1 >= params.waypoint_timeout)
    wp = jnp.where(renew, draw_waypoint(key, obstacles, params, size), wp)
    wp_time = jnp.where(renew, 0, state.waypoint_time + 1).astype(jnp.int32)
    return Leader(new_pos, vel.astype(jnp.float32), wp, wp_time, reached)


def move_followers(
    state: FlockingState,
    actions: Array,
    leader_pos: Array,
    obstacles: arena.Obstacles,
    params: FlockingParams,
    size: float,
) -> Followers:
    """Holonomic point-mass step of the alive followers, contacts on the moved positions, then their
    resolution: followers apart, off the leader, out of obstacles and walls (the last word)."""
    alive, r, n = state.alive, params.drone_radius, state.pos.shape[0]
    force = jnp.clip(actions.astype(jnp.float32), -1.0, 1.0) * params.max_force
    pos, vel = kinematics.holonomic_step(
        state.pos, state.vel, force, params.dt, max_speed=params.max_speed, drag=params.drag
    )
    pos = jnp.where(alive[:, None], pos, state.pos)
    vel = jnp.where(alive[:, None], vel, 0.0)

    dist, _ = drone_distances(pos, alive, leader_pos)
    hit_drone = jnp.any(dist[:n] < 2.0 * r - CONTACT_TOL, axis=1) & alive
    hit_obstacle = (arena.obstacle_distance(pos, obstacles) < r - CONTACT_TOL) & alive
    hit_wall = (arena.wall_distance(pos, size, size) < r - CONTACT_TOL) & alive
    touching = hit_drone | hit_obstacle | hit_wall
    pos, _ = resolve_agent_collisions(pos, alive, r, world_size=(size, size), method="allpairs")
    off = pos - leader_pos[None]
    d_leader = jnp.sqrt(jnp.sum(off**2, -1))
    normal = jnp.where(
        (d_leader > EPS)[:, None],
        off / jnp.maximum(d_leader, EPS)[:, None],
        jnp.array([1.0, 0.0]),
    )
    pos = pos + jnp.where(
        (alive & (d_leader < 2.0 * r))[:, None], normal * (2.0 * r - d_leader)[:, None], 0.0
    )
    pos, _, _ = arena.push_out(pos, r, obstacles, size, size)
    pos = jnp.where(alive[:, None], pos, state.pos)
    vel = jnp.where(touching[:, None], 0.0, vel)
    return Followers(pos, vel, touching, hit_drone, hit_obstacle, hit_wall)
