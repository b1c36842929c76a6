"""``urban-v0``'s observation: the local block (pose, options, lidar, coverage hints, suggested
command), the graph block of delivered messages and links, and the critic's global state."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.core.sensors import _FAR, _ray_discs, _slab, add_noise
from stigmax.scenarios.urban.actions import coarse_command, scripted_option
from stigmax.scenarios.urban.routes import option_targets
from stigmax.scenarios.urban.types import NEAR, UrbanParams, UrbanState
from stigmax.scenarios.urban.world import Block, pedestrian_pos, vehicle_pos

Array = jax.Array


def option_features(block: Block, state: UrbanState) -> Array:
    """``(N, M + 4, 4)``: per coarse option the geodesic bearing relative to the heading (sin,
    cos), its length within 5 m / 5 and its length / size; zeros for an option without target."""
    length, direction, valid = option_targets(block, state)
    ch, sh = jnp.cos(state.heading)[:, None], jnp.sin(state.heading)[:, None]
    dx, dy = direction[..., 0], direction[..., 1]
    rel_cos = dx * ch + dy * sh
    rel_sin = dy * ch - dx * sh
    near = jnp.clip(length, 0.0, NEAR) / NEAR
    far = jnp.clip(length / block.size, 0.0, 4.0)
    return jnp.stack([rel_sin, rel_cos, near, far], -1) * valid[..., None]


def lidar(key: Array, block: Block, state: UrbanState, params: UrbanParams, num_rays: int) -> Array:
    """``(N, num_rays)`` readings ``1 − d / lidar_range`` (plus noise, clipped to [0, 1]) against
    buildings, walls, vehicles, pedestrians and the other alive robots.

    The arithmetic of :func:`~stigmax.core.sensors.raycast_walls`, ``raycast_rects`` and
    ``raycast_discs``, with the rays' cosines and sines computed once for all three (XLA
    recomputed them in each raycast's fusion; a cosine costs tens of multiplies on this CPU):
    bit-identical to the three calls.
    """
    n, num_v, num_p = state.pos.shape[0], state.veh_s.shape[0], state.ped_u.shape[0]
    angles = state.heading[:, None] + jnp.linspace(0, 2 * jnp.pi, num_rays, endpoint=False)
    rng = params.lidar_range
    # The barrier keeps the (N, R) directions one buffer instead of re-fused into each consumer.
    dx, dy = jax.lax.optimization_barrier(
        (jnp.cos(angles).astype(jnp.float32), jnp.sin(angles).astype(jnp.float32))
    )
    ox, oy = state.pos[:, 0:1], state.pos[:, 1:2]  # (N, 1)
    _, tx = _slab(ox, dx, 0.0, block.size)
    _, ty = _slab(oy, dy, 0.0, block.size)
    d_wall = jnp.minimum(jnp.maximum(jnp.minimum(tx, ty), 0.0), rng).astype(jnp.float32)
    d = d_wall
    rc = jnp.asarray(block.rects)  # (M, 4), every building active
    if rc.shape[0]:
        tx_in, tx_out = _slab(ox[:, :, None], dx[:, :, None], rc[:, 0], rc[:, 2])  # (N, R, M)
        ty_in, ty_out = _slab(oy[:, :, None], dy[:, :, None], rc[:, 1], rc[:, 3])
        t_in = jnp.maximum(tx_in, ty_in)
        t_out = jnp.minimum(tx_out, ty_out)
        hit = jnp.ones((rc.shape[0],), bool) & (t_in <= t_out) & (t_out >= 0.0)
        dist = jnp.where(hit, jnp.maximum(t_in, 0.0), _FAR)
        d_rect = jnp.minimum(jnp.min(dist, axis=-1), rng).astype(jnp.float32)
        d = jnp.minimum(d, d_rect)
    centres = jnp.concatenate([vehicle_pos(block, state), pedestrian_pos(block, state), state.pos])
    radii = jnp.concatenate(
        [
            jnp.full((num_v,), params.vehicle_radius),
            jnp.full((num_p,), params.pedestrian_radius),
            jnp.full((n,), params.robot_radius),
        ]
    )
    others = state.alive[None, :] & ~jnp.eye(n, dtype=bool)
    visible = jnp.concatenate([jnp.ones((n, num_v + num_p), bool), others], 1)
    m = centres.shape[0]
    r = jnp.broadcast_to(jnp.asarray(radii, jnp.float32), (m,))[None, :] * jnp.ones((n, 1))
    d_disc = _ray_discs(ox - centres[None, :, 0], oy - centres[None, :, 1], r, visible, dx, dy, rng)
    d = jnp.minimum(d, d_disc)
    readings = add_noise(key, 1.0 - jnp.clip(d, 0.0, rng) / rng, params.lidar_noise)
    return jnp.clip(readings, 0.0, 1.0)


def coverage_hint(block: Block, state: UrbanState) -> Array:
    """``(N, 4)``: whether the coverage cells one cell east, north, west and south are covered
    (1 outside the block or inside a building)."""
    gx = block.cov_shape[0]
    cell = block.size / gx
    ahead = state.pos[:, None, :] + cell * jnp.array([[1, 0], [0, 1], [-1, 0], [0, -1]])
    ix = jnp.floor(ahead[..., 0] / cell).astype(jnp.int32)
    iy = jnp.floor(ahead[..., 1] / cell).astype(jnp.int32)
    inside = (ix >= 0) & (ix < gx) & (iy >= 0) & (iy < gx)
    ixc, iyc = jnp.clip(ix, 0, gx - 1), jnp.clip(iy, 0, gx - 1)
    free = jnp.asarray(block.cov_free)[iyc, ixc]
    return jnp.where(inside & free, state.covered[iyc, ixc], True).astype(jnp.float32)


def local_block(
    key: Array, block: Block, state: UrbanState, params: UrbanParams, num_rays: int
) -> Array:
    """``(N, local_dim)``, the features :func:`~.types.local_features` names."""
    n, m = state.reached.shape
    opt = option_features(block, state)  # (N, K', 4)
    ch, sh = jnp.cos(state.heading)[:, None], jnp.sin(state.heading)[:, None]
    t = state.time.astype(jnp.float32) * (1.0 / params.max_steps)
    own = jnp.stack(
        [
            state.pos[:, 0] / block.size,
            state.pos[:, 1] / block.size,
            sh[:, 0],
            ch[:, 0],
            # Times the reciprocal: XLA may turn a division by a traced scalar into that in
            # one program and not in another, and global_state must match across programs.
            state.speed * (1.0 / params.v_max),
            state.turn * (1.0 / params.omega_max),
            jnp.sum(~state.reached, 1) / m,
            jnp.broadcast_to(t, (n,)),
        ],
        -1,
    )
    priority = jnp.arange(n, dtype=jnp.float32) / max(n - 1, 1)
    local = jnp.concatenate(
        [
            own,
            opt.reshape(n, -1),
            lidar(key, block, state, params, num_rays),
            coverage_hint(block, state),
            priority[:, None],
        ],
        1,
    ).astype(jnp.float32)
    suggested = coarse_command(opt, scripted_option(local, m))
    return jnp.concatenate([local, suggested], 1)


def observe(
    key: Array,
    block: Block,
    state: UrbanState,
    params: UrbanParams,
    num_rays: int,
    graph_obs: bool,
) -> tuple[Array, UrbanState]:
    """The observation ``(N, obs_dim)``, and the state holding its local block. The graph block:
    the robot's own message as received, then per robot whether its message arrived, the link
    quality and the proximity ``1 − d / comm_range`` from the delivered position."""
    local = local_block(key, block, state, params, num_rays)
    state = state.replace(local=local)
    if not graph_obs:
        return local, state
    sender = state.inbox[None, :, :2] * block.size  # delivered positions (1, N, 2)
    d = jnp.sqrt(jnp.sum((state.pos[:, None, :] - sender) ** 2, -1))
    rec = state.received.astype(jnp.float32)
    prox = jnp.clip(1.0 - d / params.comm_range, 0.0, 1.0) * rec
    quality = state.link_q * rec
    obs = jnp.concatenate([local, state.inbox, rec, quality, prox], 1).astype(jnp.float32)
    return obs, state


def global_state(block: Block, state: UrbanState, params: UrbanParams) -> Array:
    """Per robot: its local block (as last observed), then the swarm's coverage, time and share
    of waypoints done, every robot's position relative to it / size and its share of waypoints
    left."""
    n, m = state.reached.shape
    free = float(block.cov_free.sum())
    team = jnp.stack(
        [
            jnp.sum(state.covered) / free,
            state.time.astype(jnp.float32) * (1.0 / params.max_steps),
            jnp.mean(state.reached),
        ]
    )
    rel = (state.pos[None, :, :] - state.pos[:, None, :]) / block.size  # (N, N, 2)
    left = jnp.sum(~state.reached, 1) / m
    return jnp.concatenate(
        [
            state.local,
            jnp.broadcast_to(team, (n, 3)),
            rel.reshape(n, 2 * n),
            jnp.broadcast_to(left[None], (n, n)),
        ],
        1,
    ).astype(jnp.float32)
