"""``foraging-v0``'s dynamics: motion and contacts, odometry, item pickup, carry and delivery, the
pheromone field and coverage. Pure functions on arrays, applied in this order by the env's step."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from stigmax.core import arena, field, kinematics
from stigmax.core.collisions import resolve_agent_collisions
from stigmax.core.sensors import add_noise
from stigmax.scenarios.foraging.observation import first_argmin, pairwise_sq_dist
from stigmax.scenarios.foraging.types import (
    CARRIED,
    DELIVERED,
    FAR2,
    NUM_MOVES,
    ON_GROUND,
    ForagingConfig,
    ForagingParams,
    ForagingState,
)

Array = jax.Array


class Motion(NamedTuple):
    """One step of motion: ``(N, 2)`` positions, ``(N,)`` everything else."""

    pos: Array
    heading: Array
    lin_vel: Array  # commanded, m/step
    ang_vel: Array  # commanded, rad/step
    lay: Array  # bool, deposits pheromone this step
    touching: Array  # bool, in contact with an agent, obstacle or wall after the step
    collided: Array  # bool, a new contact began this step


class ItemStep(NamedTuple):
    """Item bookkeeping of one step: ``(F, 2)`` / ``(F,)`` items, ``(N,)`` per-agent events."""

    items: Array
    status: Array
    carried: Array  # item index per agent, -1 when empty
    picked: Array  # bool, picked up an item this step
    delivering: Array  # bool, delivered an item this step
    lost: Array  # bool, lost this step
    dropped: Array  # bool, lost this step while carrying (the item stays where it fell)
    food_now: Array  # distance to the nearest item on the ground after moving, before pickups


def move(
    state: ForagingState,
    actions: Array,
    params: ForagingParams,
    config: ForagingConfig,
    method: str,
) -> Motion:
    """Applies the movement table to alive agents, then agent, obstacle and wall contacts."""
    c, size, alive = config, config.arena_size, state.alive
    move_idx = jnp.clip(actions[:, 0], 0, NUM_MOVES - 1)
    lay = (actions[:, 1] > 0) & alive
    # Movement table: forward, veer left, veer right, rotate left, rotate right.
    v_table = jnp.array([1.0, 1.0, 1.0, 0.0, 0.0]) * params.speed
    w_table = jnp.array(
        [0.0, params.turn_rate, -params.turn_rate, params.sharp_turn, -params.sharp_turn]
    )
    v = jnp.where(alive, v_table[move_idx], 0.0)
    w = jnp.where(alive, w_table[move_idx], 0.0)
    pos, heading = kinematics.unicycle_step(state.pos, state.heading, v, w, 1.0)
    pos, contacts = resolve_agent_collisions(
        pos,
        alive,
        c.agent_radius,
        world_size=(size, size),
        method=method,
        cap=c.collision_cap,
        cell_size=2.0 * c.agent_radius,
    )
    # The static world has the last word, so no agent ever ends inside an obstacle or a wall
    # (an agent-agent push may leave a small overlap, resolved on the next step).
    pos, hit_obstacle, hit_wall = arena.push_out(pos, c.agent_radius, state.obstacles, size, size)
    pos = jnp.where(alive[:, None], pos, state.pos)
    heading = jnp.where(alive, heading, state.heading)
    touching = ((contacts > 0) | hit_obstacle | hit_wall) & alive
    return Motion(pos, heading, v, w, lay, touching, touching & ~state.in_contact)


def odometry(
    key: Array, state: ForagingState, motion: Motion, params: ForagingParams
) -> tuple[Array, Array]:
    """``(odo_pos (N, 2), at_nest (N,))``: the commanded motion integrated with a relative error,
    reset to the true position inside the nest (``at_nest`` is the true position's)."""
    n = state.pos.shape[0]
    v, w, pos = motion.lin_vel, motion.ang_vel, motion.pos
    odo_err = add_noise(key, jnp.ones((n,), jnp.float32), params.odometry_noise)
    odo_pos, _ = kinematics.unicycle_step(state.odo_pos, state.heading, v * odo_err, w, 1.0)
    at_nest = jnp.sum((pos - state.nest) ** 2, -1) <= params.nest_radius**2
    return jnp.where(at_nest[:, None], pos, odo_pos), at_nest


def move_items(
    state: ForagingState,
    pos: Array,
    now_alive: Array,
    at_nest: Array,
    params: ForagingParams,
) -> ItemStep:
    """Drops of lost agents, pickups (nearest item in reach, ties to the lowest agent index), carried
    items following their carriers, deliveries inside the nest."""
    num_items = state.items.shape[0]
    alive = state.alive
    lost = alive & ~now_alive
    carried = state.carried
    carrying = carried >= 0
    items, status = state.items, state.item_status
    drop_idx = jnp.where(lost & carrying, carried, num_items)  # out of range = no-op
    status = status.at[drop_idx].set(ON_GROUND, mode="drop")
    items = items.at[drop_idx].set(pos, mode="drop")
    dropped = lost & carrying
    carried = jnp.where(lost, -1, carried)
    carrying = carried >= 0

    d2 = pairwise_sq_dist(pos, items)  # (N, F)
    on_ground = status == ON_GROUND
    # With state.food_dist (the same before moving) this gives the searcher's progress for shaping.
    food_now = jnp.sqrt(jnp.minimum(jnp.min(jnp.where(on_ground[None], d2, jnp.inf), axis=1), FAR2))
    reach = (d2 <= params.pickup_radius**2) & on_ground[None] & (now_alive & ~carrying)[:, None]
    want = first_argmin(jnp.where(reach, d2, jnp.inf))
    has_want = jnp.any(reach, axis=1)
    claim = has_want[:, None] & (want[:, None] == jnp.arange(num_items)[None])
    # The lowest claiming agent per item (0 when none claims it, as argmax would give), by a plain
    # min reduction: argmax is a slow scalar pair reduction on CPU.
    n = pos.shape[0]
    agent_ids = jnp.arange(n, dtype=jnp.int32)[:, None]
    winner = jnp.min(jnp.where(claim, agent_ids, n), axis=0)
    winner = jnp.where(winner < n, winner, 0)
    picked = has_want & (winner[want] == jnp.arange(pos.shape[0]))
    carried = jnp.where(picked, want, carried)
    status = status.at[jnp.where(picked, want, num_items)].set(CARRIED, mode="drop")
    carrying = carried >= 0

    carry_idx = jnp.where(carrying, carried, num_items)
    items = items.at[carry_idx].set(pos, mode="drop")
    delivering = carrying & now_alive & at_nest
    status = status.at[jnp.where(delivering, carried, num_items)].set(DELIVERED, mode="drop")
    carried = jnp.where(delivering, -1, carried)
    return ItemStep(items, status, carried, picked, delivering, lost, dropped, food_now)


def update_pheromone(
    state: ForagingState, pos: Array, lay: Array, params: ForagingParams, cell_size: float
) -> Array:
    """Deposit, diffuse, evaporate; an all-zero field when the pheromone is off."""
    on = jnp.asarray(params.pheromone_enabled, jnp.float32)
    amount = lay.astype(jnp.float32) * params.deposit_amount * on
    ph = field.deposit(state.pheromone, pos, amount, cell_size, open_mask=state.open_cells)
    ph = field.diffuse(ph, params.diffusion, state.open_cells)
    return field.evaporate(ph, params.evaporation) * on


def visit(visited: Array, pos: Array, alive: Array, arena_size: float) -> Array:
    """Marks the coverage cells ``(Cv, Cv)`` under alive agents as visited."""
    cells = visited.shape[0]
    idx = field.point_to_cell(pos, arena_size / cells, (cells, cells))
    flat = jnp.where(alive, idx[:, 0] * cells + idx[:, 1], cells * cells)  # dead: dropped
    return visited.reshape(-1).at[flat].set(True, mode="drop").reshape(cells, cells)
