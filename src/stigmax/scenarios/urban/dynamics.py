"""``urban-v0``'s motion: robot drive with inverse dynamics and energy, traffic, push-outs."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.core import kinematics
from stigmax.core.arena import push_out
from stigmax.scenarios.urban.types import UrbanParams, UrbanState
from stigmax.scenarios.urban.world import Block, obstacles, pedestrian_pos, vehicle_pos

Array = jax.Array


def drive(state: UrbanState, cmd: Array, params: UrbanParams) -> tuple[Array, Array, Array, Array]:
    """The command ``(N, 2)`` (fractions of the limits) under the acceleration limits, and the
    wheel torques that produce it: ``v, ω``, the power drawn (W) and ``Σ|τ| / t_max``, ``(N,)``
    each; dead robots stand still."""
    dt, alive = params.dt, state.alive
    v_cmd = jnp.clip(
        jnp.where(cmd[:, 0] >= 0, cmd[:, 0] * params.v_max, -cmd[:, 0] * params.v_min),
        params.v_min,
        params.v_max,
    )
    w_cmd = cmd[:, 1] * params.omega_max
    v = state.speed + jnp.clip(v_cmd - state.speed, -params.accel_max * dt, params.accel_max * dt)
    w = state.turn + jnp.clip(w_cmd - state.turn, -params.alpha_max * dt, params.alpha_max * dt)
    v, w = jnp.where(alive, v, 0.0), jnp.where(alive, w, 0.0)
    # Inverse dynamics: the wheel torques that produce this step's accelerations.
    force = params.mass * (v - state.speed) / dt + params.lin_damping * v
    moment = params.inertia * (w - state.turn) / dt + params.ang_damping * w
    half = params.wheel_radius / 2.0
    tau_r = half * (force + 2.0 * moment / params.wheel_base)
    tau_l = half * (force - 2.0 * moment / params.wheel_base)
    w_l, w_r = kinematics.unicycle_to_wheels(v, w, params.wheel_base)
    power = (
        jnp.abs(tau_l * w_l / params.wheel_radius)
        + jnp.abs(tau_r * w_r / params.wheel_radius)
        + params.copper_loss * (tau_l**2 + tau_r**2)
    )
    torque_term = (jnp.abs(tau_l) + jnp.abs(tau_r)) / params.t_max
    return v, w, power, torque_term


def braking(block: Block, state: UrbanState, params: UrbanParams) -> Array:
    """``(V,)`` bool: an alive robot is in the vehicle's lane within ``vehicle_brake_distance``
    of its front (the vehicle holds this step)."""
    if state.veh_s.shape[0] == 0:
        return jnp.zeros((0,), bool)
    nl = len(block.lanes)
    horizontal = state.veh_lane < nl
    vp = vehicle_pos(block, state)
    rel = state.pos[None, :, :] - vp[:, None, :]  # (V, N, 2)
    along = jnp.where(horizontal[:, None], rel[..., 0], rel[..., 1]) * state.veh_dir[:, None]
    across = jnp.where(horizontal[:, None], rel[..., 1], rel[..., 0])
    reach = params.vehicle_radius + params.robot_radius
    ahead = (along > 0) & (along < reach + params.vehicle_brake_distance)
    in_lane = jnp.abs(across) < reach + 0.2
    return jnp.any(ahead & in_lane & state.alive[None, :], axis=1)


def move_traffic(key: Array, block: Block, state: UrbanState, params: UrbanParams) -> UrbanState:
    """Vehicles drive (holding for a robot ahead in their lane) and turn back at the block's
    edge; pedestrians walk their rings and turn back at random."""
    dt = params.dt
    veh_s = state.veh_s + state.veh_dir * params.vehicle_speed * dt * ~braking(block, state, params)
    lo, hi = params.vehicle_radius, block.size - params.vehicle_radius
    veh_dir = jnp.where((veh_s > hi) | (veh_s < lo), -state.veh_dir, state.veh_dir)
    veh_s = jnp.clip(veh_s, lo, hi)
    turn_back = jax.random.bernoulli(
        key, jnp.clip(params.pedestrian_turn_rate * dt, 0.0, 1.0), state.ped_dir.shape
    )
    ped_dir = jnp.where(turn_back, -state.ped_dir, state.ped_dir)
    ped_u = jnp.mod(state.ped_u + ped_dir * params.pedestrian_speed * dt, 4 * block.ring_side)
    return state.replace(veh_s=veh_s, veh_dir=veh_dir, ped_u=ped_u, ped_dir=ped_dir)


def push_robots(
    block: Block, traffic: UrbanState, pos: Array, old_pos: Array, params: UrbanParams
) -> Array:
    """Robots ``pos (N, 2)`` pushed out of the vehicles and pedestrians of ``traffic``, then out
    of the buildings and walls; dead robots stay at ``old_pos``."""
    num_v, num_p = traffic.veh_s.shape[0], traffic.ped_u.shape[0]
    movers = jnp.concatenate([vehicle_pos(block, traffic), pedestrian_pos(block, traffic)])
    m_rad = jnp.concatenate(
        [
            jnp.full((num_v,), params.vehicle_radius),
            jnp.full((num_p,), params.pedestrian_radius),
        ]
    )
    if movers.shape[0]:
        diff = pos[:, None, :] - movers[None]
        dist = jnp.sqrt(jnp.sum(diff**2, -1) + 1e-12)
        depth = jnp.maximum(m_rad[None] + params.robot_radius - dist, 0.0)
        pos = pos + jnp.sum(diff / dist[..., None] * depth[..., None], 1)
    pos, _, _ = push_out(pos, params.robot_radius, obstacles(block), block.size, block.size)
    return jnp.where(traffic.alive[:, None], pos, old_pos)
