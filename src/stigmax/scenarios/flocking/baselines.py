"""Classical flocking models for ``flocking-v0`` that follow the leader: Boids, Vicsek, Couzin and
Olfati-Saber, each on its own drone's extended observation (the baselines of issue 8; see
``docs/scenarios/flocking.md``)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stigmax.core.env import MultiAgentEnv
from stigmax.core.policy import Policy, register_policy
from stigmax.scenarios.flocking.types import NUM_OBS, NUM_RAYS, OBSTACLE_RAYS, VEL

Array = jax.Array

_RAY_RAD = np.deg2rad(15.0 * np.arange(NUM_RAYS))
RAY_DIRS = np.stack([np.cos(_RAY_RAD), np.sin(_RAY_RAD)], axis=1).astype(np.float32)
"""``(24, 2)`` unit vectors of the rays (ray k at k·15°, counter-clockwise from +x)."""
_EPS = 1e-6


def _unit(v: Array) -> Array:
    n = jnp.linalg.norm(v, axis=-1, keepdims=True)
    return jnp.where(n > _EPS, v / jnp.maximum(n, _EPS), 0.0)


class FlockView:
    """The parts of a ``flocking-v0`` observation (with ``extended_obs``) in the env's units.

    Attributes:
        vel: ``(N, 2)`` own velocity.
        obstacle: ``(N, 24)`` distance to the nearest wall/obstacle along each ray (r_sense = miss).
        leader: ``(N, 2)`` leader position relative to the drone; ``leader_seen`` ``(N,)``.
        rel_pos, rel_vel: ``(N, k, 2)`` the nearest sensed followers, relative; ``valid`` ``(N, k)``.
    """

    def __init__(self, obs: Array, r_sense: float, max_speed: float, k: int) -> None:
        self.vel = obs[:, VEL] * max_speed
        self.obstacle = obs[:, OBSTACLE_RAYS] * r_sense
        self.leader = obs[:, NUM_OBS : NUM_OBS + 2] * r_sense
        self.leader_seen = obs[:, NUM_OBS + 2] > 0.5
        nb = obs[:, NUM_OBS + 3 : NUM_OBS + 3 + 5 * k].reshape(obs.shape[0], k, 5)
        self.rel_pos = nb[..., 0:2] * r_sense
        self.rel_vel = nb[..., 2:4] * max_speed
        self.valid = nb[..., 4] > 0.5
        self.dist = jnp.linalg.norm(self.rel_pos, axis=-1)
        self.leader_dist = jnp.linalg.norm(self.leader, axis=-1)

    def leader_pull(self, standoff: float) -> Array:
        """``(N, 2)``: towards the leader beyond ``standoff``, away from it inside, magnitude
        ``clip((d − standoff) / standoff, −1, 1)``; zero when it is not sensed.

        The leader is a drone (touching it is a collision), so a follower seeks the ring at
        ``standoff`` around it rather than its centre."""
        gain = jnp.clip((self.leader_dist - standoff) / standoff, -1.0, 1.0)
        return jnp.where(self.leader_seen[:, None], _unit(self.leader) * gain[:, None], 0.0)

    def with_leader(self) -> tuple[Array, Array, Array]:
        """The neighbours plus the leader as one more row: ``rel_pos (N, k+1, 2)``, ``valid``,
        ``dist``. Its velocity is not observed, so only position terms (separation, repulsion,
        lattice spacing) use it."""
        pos = jnp.concatenate([self.rel_pos, self.leader[:, None]], axis=1)
        valid = jnp.concatenate([self.valid, self.leader_seen[:, None]], axis=1)
        dist = jnp.concatenate([self.dist, self.leader_dist[:, None]], axis=1)
        return pos, valid, dist

    def obstacle_repulsion(self, radius: float) -> Array:
        """``(N, 2)``: away from every ray hit closer than ``radius``, weight ``(1 − d/radius)²``."""
        w = jnp.square(jnp.clip(1.0 - self.obstacle / radius, 0.0, 1.0))
        return -(w @ jnp.asarray(RAY_DIRS))


class _FlockPolicy(Policy):
    """Shared plumbing: reads the env's constants, checks the extended block, and turns a desired
    velocity (units/s) into the acceleration command ``Δv / (max_force · dt)`` clipped to [−1, 1]².

    Subclasses set their defaults from :meth:`checked_params` (which refuses another env first),
    then call ``super().__init__`` to apply the overrides."""

    @classmethod
    def checked_params(cls, env: MultiAgentEnv) -> Any:
        """The env's default params, after checking it is ``flocking-v0`` with ``extended_obs``."""
        c = getattr(env, "config", None)
        if getattr(env, "env_id", None) != "flocking-v0" or c is None:
            raise ValueError(f"policy {cls.name!r} supports flocking-v0 only, got {env!r}")
        if not c.extended_obs:
            raise ValueError(
                f"policy {cls.name!r} needs env_config.extended_obs = true (the leader and "
                "neighbour block the classical models read); the 54 raycast features alone do "
                "not say which drone a ray hit or how fast it moves"
            )
        return env.default_params

    def __init__(self, env: MultiAgentEnv, **overrides: Any) -> None:
        super().__init__(env)
        c = env.config  # type: ignore[attr-defined]
        p = self.checked_params(env)
        self.k = int(c.extended_neighbours)
        self.r_sense = float(p.r_sense)
        self.max_speed = float(p.max_speed)
        self.max_force = float(p.max_force)
        self.dt = float(p.dt)
        # Followers keep the good zone's inner edge from the leader (see FlockView.leader_pull).
        if not hasattr(self, "r_leader"):
            self.r_leader = float(p.r_in)
        for name, value in overrides.items():
            if not hasattr(self, name):
                raise ValueError(
                    f"{type(self).__name__} has no setting {name!r}; allowed: "
                    f"{sorted(k for k in vars(self) if not k.startswith('_'))}"
                )
            setattr(self, name, float(value))

    def velocity_to_action(self, vel: Array, desired: Array) -> Array:
        """The acceleration command that reaches ``desired`` (units/s) in one step, clipped."""
        desired = desired * jnp.minimum(
            1.0,
            self.max_speed / jnp.maximum(jnp.linalg.norm(desired, axis=-1, keepdims=True), _EPS),
        )
        return jnp.clip((desired - vel) / (self.max_force * self.dt), -1.0, 1.0)

    def view(self, obs: Array) -> FlockView:
        return FlockView(obs, self.r_sense, self.max_speed, self.k)


class BoidsPolicy(_FlockPolicy):
    """Reynolds (1987) boids: separation (inverse-square, inside ``r_separation``, the leader
    included), alignment, cohesion, leader pull and obstacle avoidance, weighted and summed, flown at
    ``speed``."""

    name = "boids"

    def __init__(self, env: MultiAgentEnv, **overrides: Any) -> None:
        p = self.checked_params(env)
        self.r_separation = float(p.r_in)
        self.w_separation = 1.5
        self.w_alignment = 1.0
        self.w_cohesion = 1.0
        self.w_leader = 1.0
        self.w_avoid = 2.0
        self.r_avoid = float(p.r_in)
        self.speed = 0.8 * float(p.max_speed)
        super().__init__(env, **overrides)

    def act(self, key: Array, obs: Array, carry: Any) -> tuple[Array, Any]:
        v = self.view(obs)
        valid = v.valid[..., None]
        pos_l, valid_l, dist_l = v.with_leader()  # the leader is separated from like a neighbour
        close = (valid_l & (dist_l < self.r_separation))[..., None]
        sep = -jnp.sum(
            jnp.where(close, pos_l / jnp.maximum(dist_l[..., None] ** 2, _EPS), 0.0), axis=1
        )
        count = jnp.maximum(jnp.sum(valid, axis=1), 1)
        mean_vel = v.vel + jnp.sum(jnp.where(valid, v.rel_vel, 0.0), axis=1) / count
        ali = jnp.where(jnp.any(valid, axis=1), mean_vel - v.vel, 0.0)
        coh = jnp.sum(jnp.where(valid, v.rel_pos, 0.0), axis=1) / count
        lead = v.leader_pull(self.r_leader)
        steer = (
            self.w_separation * _unit(sep)
            + self.w_alignment * ali / self.max_speed
            + self.w_cohesion * coh / self.r_sense
            + self.w_leader * lead
            + self.w_avoid * v.obstacle_repulsion(self.r_avoid)
        )
        return self.velocity_to_action(v.vel, self.speed * _unit(steer)), carry


class VicsekPolicy(_FlockPolicy):
    """Vicsek et al. (1995): constant ``speed``, heading = summed unit velocities of itself and the
    neighbours within ``r_align``, plus angular noise of amplitude ``eta`` ∈ [0, 2π]; the leader pull
    (``leader_weight``, 0 = the original model) and obstacle repulsion (``avoid_weight``) join the sum."""

    name = "vicsek"

    def __init__(self, env: MultiAgentEnv, **overrides: Any) -> None:
        p = self.checked_params(env)
        self.r_align = float(p.r_out)
        self.eta = 0.3
        self.leader_weight = 1.0
        self.avoid_weight = 2.0
        self.r_avoid = float(p.r_in)
        self.speed = 0.8 * float(p.max_speed)
        super().__init__(env, **overrides)
        if not 0.0 <= self.eta <= 2.0 * np.pi:
            raise ValueError(f"VicsekPolicy eta = {self.eta} is not allowed; allowed: [0, 2π]")

    def act(self, key: Array, obs: Array, carry: Any) -> tuple[Array, Any]:
        v = self.view(obs)
        near = (v.valid & (v.dist < self.r_align))[..., None]
        own = _unit(v.vel)
        heading = own + jnp.sum(jnp.where(near, _unit(v.vel[:, None] + v.rel_vel), 0.0), axis=1)
        heading = heading + self.leader_weight * v.leader_pull(self.r_leader)
        heading = heading + self.avoid_weight * v.obstacle_repulsion(self.r_avoid)
        angle = jnp.arctan2(heading[:, 1], heading[:, 0])
        angle = angle + self.eta * jax.random.uniform(key, angle.shape, minval=-0.5, maxval=0.5)
        desired = self.speed * jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=1)
        return self.velocity_to_action(v.vel, desired), carry


class CouzinPolicy(_FlockPolicy):
    """Couzin et al. (2002, 2005): repulsion from anyone within ``r_repulsion`` (the leader too)
    overrides orientation (< ``r_orientation``) and attraction (< ``r_attraction``); every follower is
    informed (leader pull, weight ``omega``); turns at most ``max_turn`` per step at constant speed."""

    name = "couzin"

    def __init__(self, env: MultiAgentEnv, **overrides: Any) -> None:
        p = self.checked_params(env)
        self.r_repulsion = float(p.r_too_close) * 1.5
        self.r_orientation = float(p.r_out)
        self.r_attraction = float(p.r_sense)
        self.omega = 0.5
        self.max_turn = float(np.deg2rad(40.0))
        self.r_avoid = float(p.r_in)
        self.avoid_weight = 2.0
        self.speed = 0.8 * float(p.max_speed)
        super().__init__(env, **overrides)

    def act(self, key: Array, obs: Array, carry: Any) -> tuple[Array, Any]:
        v = self.view(obs)
        valid, d = v.valid, v.dist
        pos_l, valid_l, dist_l = v.with_leader()  # the leader is in the zone of repulsion too
        zr = (valid_l & (dist_l < self.r_repulsion))[..., None]
        zo = (valid & (d >= self.r_repulsion) & (d < self.r_orientation))[..., None]
        za = (valid & (d >= self.r_orientation) & (d < self.r_attraction))[..., None]
        repel = -jnp.sum(jnp.where(zr, _unit(pos_l), 0.0), axis=1)
        orient = jnp.sum(jnp.where(zo, _unit(v.vel[:, None] + v.rel_vel), 0.0), axis=1)
        attract = jnp.sum(jnp.where(za, _unit(v.rel_pos), 0.0), axis=1)
        social = jnp.where(
            jnp.any(zr, axis=(1, 2))[:, None],
            _unit(repel),
            _unit(_unit(v.vel) * jnp.any(zo, axis=(1, 2))[:, None] + orient + attract),
        )
        lead = v.leader_pull(self.r_leader)
        want = _unit(
            social + self.omega * lead + self.avoid_weight * v.obstacle_repulsion(self.r_avoid)
        )
        current = jnp.where(
            jnp.linalg.norm(v.vel, axis=1, keepdims=True) > _EPS, _unit(v.vel), want
        )
        a0 = jnp.arctan2(current[:, 1], current[:, 0])
        turn = jnp.arctan2(want[:, 1], want[:, 0]) - a0
        turn = (turn + jnp.pi) % (2.0 * jnp.pi) - jnp.pi
        a1 = a0 + jnp.clip(turn, -self.max_turn, self.max_turn)
        moving = jnp.linalg.norm(want, axis=1) > _EPS
        a1 = jnp.where(moving, a1, a0)
        desired = self.speed * jnp.stack([jnp.cos(a1), jnp.sin(a1)], axis=1)
        return self.velocity_to_action(v.vel, desired), carry


def sigma_norm(z: Array, eps: float) -> Array:
    """Olfati-Saber's σ-norm ``(sqrt(1 + ε‖z‖²) − 1)/ε`` of the last axis (differentiable at 0)."""
    return (jnp.sqrt(1.0 + eps * jnp.sum(z * z, axis=-1)) - 1.0) / eps


def bump(z: Array, h: float) -> Array:
    """The bump function ρ_h: 1 on [0, h), a cosine fall to 0 on [h, 1], 0 beyond."""
    fall = 0.5 * (1.0 + jnp.cos(jnp.pi * (z - h) / (1.0 - h)))
    return jnp.where(z < h, 1.0, jnp.where(z <= 1.0, fall, 0.0))


def phi_alpha(z: Array, r_alpha: Array, d_alpha: Array, a: float, b: float, h: float) -> Array:
    """The α-agents' action function: zero at the lattice distance, attractive beyond it,
    repulsive inside, fading to zero at the interaction range (all in σ-norm units)."""
    c = abs(a - b) / np.sqrt(4.0 * a * b)
    s = z - d_alpha + c
    phi = 0.5 * ((a + b) * s / jnp.sqrt(1.0 + s * s) + (a - b))
    return bump(z / r_alpha, h) * phi


class OlfatiSaberPolicy(_FlockPolicy):
    """Olfati-Saber (2006), algorithm 3: α-lattice gradient (leader included) and velocity
    consensus, β-agents at the obstacle rays' hits, and a γ-agent pulling to the ring at ``r_leader``
    around the leader when sensed, its velocity term damped towards the neighbours' mean."""

    name = "olfati_saber"

    def __init__(self, env: MultiAgentEnv, **overrides: Any) -> None:
        p = self.checked_params(env)
        self.d = 0.5 * (float(p.r_in) + float(p.r_out))  # the middle of the good zone
        self.r = float(p.r_sense)
        self.d_beta = float(p.r_in)
        self.eps = 0.1
        self.h_alpha = 0.2
        self.h_beta = 0.9
        self.a = 5.0
        self.b = 5.0
        self.c_alpha = 1.0
        self.c_beta = 3.0
        self.c1 = 0.4
        self.c2 = 0.6
        self.speed = float(p.max_speed)
        super().__init__(env, **overrides)

    def act(self, key: Array, obs: Array, carry: Any) -> tuple[Array, Any]:
        v = self.view(obs)
        eps = self.eps
        r_a, d_a = sigma_norm(jnp.array([self.r]), eps), sigma_norm(jnp.array([self.d]), eps)
        # The α-lattice includes the leader (a drone); consensus only the followers (whose
        # velocities are observed).
        pos_l, valid_l, _ = v.with_leader()
        z_l = sigma_norm(pos_l, eps)
        n_ij = pos_l / jnp.sqrt(1.0 + eps * jnp.sum(pos_l**2, axis=-1, keepdims=True))
        grad = phi_alpha(z_l, r_a, d_a, self.a, self.b, self.h_alpha)[..., None] * n_ij
        u_alpha = jnp.sum(jnp.where(valid_l[..., None], grad, 0.0), axis=1)
        z = sigma_norm(v.rel_pos, eps)
        adj = bump(z / r_a, self.h_alpha)[..., None]
        valid = v.valid[..., None]
        u_consensus = jnp.sum(jnp.where(valid, adj * v.rel_vel, 0.0), axis=1)
        # β-agents: the obstacle rays' hit points, repulsive within d_beta.
        hits = v.obstacle[..., None] * jnp.asarray(RAY_DIRS)[None]  # (N, 24, 2) relative
        d_b = sigma_norm(jnp.array([self.d_beta]), eps)
        zb = sigma_norm(hits, eps)
        sb = zb - d_b
        phi_b = bump(zb / d_b, self.h_beta) * (sb / jnp.sqrt(1.0 + sb * sb) - 1.0)
        n_b = hits / jnp.sqrt(1.0 + eps * jnp.sum(hits**2, axis=-1, keepdims=True))
        u_beta = jnp.sum(phi_b[..., None] * n_b, axis=1)
        # γ-agent: the leader's position when sensed; velocity damped towards the neighbours'.
        count = jnp.maximum(jnp.sum(v.valid, axis=1, keepdims=True), 1)
        mean_rel_vel = jnp.sum(jnp.where(valid, v.rel_vel, 0.0), axis=1) / count
        # γ-agent: navigational feedback to the ring at r_leader around the leader, not its centre.
        to_ring = _unit(v.leader) * (v.leader_dist - self.r_leader)[:, None]
        u_gamma = jnp.where(v.leader_seen[:, None], self.c1 * to_ring, 0.0) + self.c2 * mean_rel_vel
        u = self.c_alpha * (u_alpha + u_consensus) + self.c_beta * u_beta + u_gamma
        desired = v.vel + u * self.dt
        return self.velocity_to_action(v.vel, desired), carry


for _cls in (BoidsPolicy, VicsekPolicy, CouzinPolicy, OlfatiSaberPolicy):
    register_policy(_cls.name, _cls)
