"""Controllers for ``urban-v0`` (seeds/004): the hierarchical policy and the document's baselines.

All act in the env's ``command`` mode on each robot's own observation (the local block, and the
graph block where a controller uses messages). Their rules: ``docs/scenarios/urban.md``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from stigmax.core.env import MultiAgentEnv
from stigmax.core.policy import Policy, register_policy
from stigmax.scenarios.urban.actions import coarse_command, option_block, refined, scripted_option
from stigmax.scenarios.urban.env import UrbanEnv
from stigmax.scenarios.urban.types import NUM_MSG, NUM_REGIONS, local_features

Array = jax.Array


def checked_env(env: MultiAgentEnv, name: str) -> UrbanEnv:
    """The urban env under ``env`` (unwrapped), or a ValueError naming the policy."""
    inner = getattr(env, "unwrapped", env)
    if not isinstance(inner, UrbanEnv):
        raise ValueError(f"{name} acts in urban-v0 only, not in {env.env_id}")
    if inner.config.action_mode != "command":
        raise ValueError(
            f"{name} acts in urban-v0's 'command' action mode; this env has action_mode = "
            f"{inner.config.action_mode!r}"
        )
    return inner


class _UrbanPolicy(Policy):
    """Shared layout lookups of the urban controllers."""

    name = "urban"

    def __init__(self, env: MultiAgentEnv) -> None:
        super().__init__(env)
        self.urban = checked_env(env, self.name)
        cfg = self.urban.config
        self.m = cfg.waypoints_per_robot
        self.names = {f: i for i, f in enumerate(local_features(self.m, cfg.num_rays))}
        self.local_dim = self.urban.local_dim
        self.num_rays = cfg.num_rays
        self.lidar = self.names["lidar_0"]
        p = self.urban.default_params
        self.lidar_range = jnp.asarray(p.lidar_range, jnp.float32)

    def lidar_distance(self, obs: Array) -> Array:
        """``(N, R)`` lidar distances in m (ray 0 straight ahead, counter-clockwise)."""
        reading = obs[:, self.lidar : self.lidar + self.num_rays]
        return (1.0 - reading) * self.lidar_range

    def suggested(self, obs: Array) -> Array:
        """The env's suggested command ``(N, 2)``: the last two local features."""
        return obs[:, self.local_dim - 2 : self.local_dim]


class NearestWaypoint(_UrbanPolicy):
    """The suggested command: the shortest path to the nearest remaining waypoint, nothing else."""

    name = "urban_nearest"

    def act(self, key: Array, obs: Array, carry: Any) -> tuple[Array, Any]:
        return self.suggested(obs), carry


class NearestOption(_UrbanPolicy):
    """A scripted coarse module: the nearest remaining waypoint's option, else hold (the coarse
    command the refinement module is trained under); for :class:`UrbanHierarchical`."""

    name = "urban_nearest_option"

    def act(self, key: Array, obs: Array, carry: Any) -> tuple[Array, Any]:
        return scripted_option(obs[:, : self.local_dim], self.m), carry


class PriorityPlanner(_UrbanPolicy):
    """``urban_planner``: the document's rule-based baseline, priorities and static avoidance.

    Each robot follows the shortest path around the buildings to its nearest remaining waypoint
    (the env's suggested command) and stops for a higher-priority robot (lower index) with work
    left whose delivered message places it close ahead; vehicles, pedestrians and lower-priority
    robots are not avoided.

    Args:
        env: an ``urban-v0`` env in ``command`` mode.
        yield_distance: a higher-priority robot closer than this (m, from its delivered position)
            and within ``yield_angle`` of the heading makes this one stop.
        yield_angle: half-width of the "ahead" cone, rad.
    """

    name = "urban_planner"

    def __init__(
        self, env: MultiAgentEnv, yield_distance: float = 2.5, yield_angle: float = 1.0
    ) -> None:
        super().__init__(env)
        if self.urban.graph_layout is None:
            raise ValueError(f"{self.name} reads the robots' messages: needs graph_obs = true")
        self.yield_distance = float(yield_distance)
        self.yield_angle = float(yield_angle)

    def neighbours_ahead(self, obs: Array, distance: float, angle: float) -> Array:
        """``(N, N)`` bool: j still has waypoints left and its delivered position is within
        ``distance`` m and ``angle`` rad of i's heading (only where j's message reached i)."""
        n = obs.shape[0]
        size = self.urban.size
        o = self.local_dim
        received = obs[:, o + NUM_MSG : o + NUM_MSG + n] > 0.5
        msg = obs[:, o : o + NUM_MSG]  # row j: j's delivered message
        busy = msg[:, NUM_MSG - 1] > 0  # j still has waypoints left: a parked robot is passed
        own = obs[:, :2] * size
        other = msg[None, :, :2] * size
        rel = other - own[:, None, :]
        dist = jnp.sqrt(jnp.sum(rel**2, -1) + 1e-12)
        heading = jnp.arctan2(obs[:, self.names["heading_sin"]], obs[:, self.names["heading_cos"]])
        bearing = jnp.arctan2(rel[..., 1], rel[..., 0]) - heading[:, None]
        bearing = (bearing + jnp.pi) % (2 * jnp.pi) - jnp.pi
        return received & busy[None, :] & (dist < distance) & (jnp.abs(bearing) < angle)

    def act(self, key: Array, obs: Array, carry: Any) -> tuple[Array, Any]:
        n = obs.shape[0]
        ahead = self.neighbours_ahead(obs, self.yield_distance, self.yield_angle)
        higher = jnp.arange(n)[None, :] < jnp.arange(n)[:, None]  # j outranks i
        must_yield = jnp.any(ahead & higher, axis=1)
        cmd = self.suggested(obs)
        stopped = cmd.at[:, 0].set(0.0)  # stop, keep turning onto the path
        return jnp.where(must_yield[:, None], stopped, cmd), carry


class BDICarry(NamedTuple):
    """A BDI robot's intention and the bookkeeping behind it."""

    intention: Array  # (N,) int32: DELIVER, REPLAN
    best: Array  # (N,) the shortest geodesic length to the committed waypoint lately, m
    since: Array  # (N,) int32 steps since it last shrank by stall_progress (or in replan)
    left: Array  # (N,) the share of waypoints left at the last step


DELIVER, REPLAN = 0, 1


class BDIAgent(_UrbanPolicy):
    """``urban_bdi``: a belief–desire–intention agent with hand-written goals.

    Desires in order: safety, delivery, energy. Intentions: ``avoid`` while the lidar sees
    something within ``caution`` m ahead, else ``deliver`` to the nearest remaining waypoint
    until it stalls, then ``replan`` to the second-nearest (or a quarter) for ``replan_steps``;
    once all are reached, ``hold``.

    Args:
        env: an ``urban-v0`` env in ``command`` mode.
        caution: an obstacle ahead closer than this (m) triggers the ``avoid`` intention.
        danger: closer than this, stop.
        cruise: speed as a share of ``v_max`` while delivering (the energy desire).
        stall_steps: steps without progress after which the robot re-plans.
        stall_progress: progress (m) that counts as progress.
        replan_steps: how long a re-plan is kept before the nearest waypoint is retried.
    """

    name = "urban_bdi"

    def __init__(
        self,
        env: MultiAgentEnv,
        caution: float = 1.0,
        danger: float = 0.4,
        cruise: float = 0.8,
        stall_steps: int = 12,
        stall_progress: float = 0.5,
        replan_steps: int = 12,
    ) -> None:
        super().__init__(env)
        self.caution, self.danger, self.cruise = float(caution), float(danger), float(cruise)
        self.stall_steps, self.replan_steps = int(stall_steps), int(replan_steps)
        self.stall_progress = float(stall_progress)
        self.size = self.urban.size

    def init_carry(self, num_agents: int) -> BDICarry:
        return BDICarry(
            intention=jnp.zeros((num_agents,), jnp.int32),
            best=jnp.full((num_agents,), 1e6),
            since=jnp.zeros((num_agents,), jnp.int32),
            left=jnp.full((num_agents,), -1.0),
        )

    def act(self, key: Array, obs: Array, carry: BDICarry) -> tuple[Array, BDICarry]:
        opts = option_block(obs[:, : self.local_dim], self.m)  # (N, M + 4, 4)
        left = obs[:, self.names["left"]]
        length = opts[:, 0, 3] * self.size  # geodesic length to the nearest remaining waypoint
        # Belief revision: a waypoint reached (fewer left) restarts the commitment.
        fresh = left != carry.left
        improved = length < carry.best - self.stall_progress
        best = jnp.where(fresh | improved, length, carry.best)
        since = jnp.where(fresh | improved, 0, carry.since + 1)
        stalled = (carry.intention == DELIVER) & (since >= self.stall_steps)
        done_replan = (carry.intention == REPLAN) & (since >= self.replan_steps)
        intention = jnp.where(
            stalled, REPLAN, jnp.where(done_replan | fresh, DELIVER, carry.intention)
        )
        since = jnp.where(stalled | done_replan, 0, since)
        best = jnp.where(done_replan, length, best)
        # Replan target: the second-nearest waypoint when two or more are left, else a quarter
        # (the one whose path starts closest to the current heading).
        two_left = left * self.m >= 1.5
        quarter_cos = opts[:, self.m : self.m + NUM_REGIONS, 1]
        quarter = self.m + jnp.argmax(quarter_cos, axis=1)
        replan_option = jnp.where(two_left, 1, quarter)
        hold = self.m + NUM_REGIONS
        option = jnp.where(left > 0, jnp.where(intention == REPLAN, replan_option, 0), hold)
        cmd = coarse_command(opts, option)
        cmd = cmd.at[:, 0].multiply(self.cruise)
        # The safety desire overrides: avoid what is ahead, stop when it is too close.
        dist = self.lidar_distance(obs)  # (N, R); ray 0 ahead, rays k and R - k mirror
        r = self.num_rays
        front = jnp.concatenate(
            [dist[:, :1], dist[:, 1 : 1 + max(r // 8, 1)], dist[:, r - max(r // 8, 1) :]], 1
        )
        nearest_ahead = jnp.min(front, axis=1)
        left_space = jnp.mean(dist[:, 1 : r // 2], axis=1)
        right_space = jnp.mean(dist[:, r // 2 + 1 :], axis=1)
        away = jnp.where(left_space >= right_space, 1.0, -1.0)
        avoid = nearest_ahead < self.caution
        avoid_cmd = jnp.stack(
            [jnp.where(nearest_ahead < self.danger, 0.0, 0.3 * self.cruise), away], -1
        )
        action = jnp.where(avoid[:, None], avoid_cmd, cmd)
        return action, BDICarry(intention, best, since, left)


class UrbanHierarchical(_UrbanPolicy):
    """The document's hierarchical policy: coarse options (MAPPO) + continuous refinement (DDPG).

    Args:
        env: an ``urban-v0`` env in ``command`` mode.
        coarse: the coarse module: a trained policy from the ``coarse`` action mode (its
            :meth:`~stigmax.policies.learned.LearnedPolicy.act_raw` gives the option) or any
            Policy whose actions are options.
        refine: the refinement module, trained in ``refine`` mode (it reads the local block with
            the coarse command in its last two features and returns the correction δ), or None
            for the coarse policy alone.
    """

    name = "urban_hier"

    def __init__(self, env: MultiAgentEnv, coarse: Policy, refine: Policy | None = None) -> None:
        super().__init__(env)
        for arg, module in (("coarse", coarse), ("refine", refine)):
            if module is not None and not isinstance(module, Policy):
                raise ValueError(
                    f"{self.name} {arg} = {module!r} is not allowed; allowed: a Policy instance"
                )
        self.coarse = coarse
        self.refine = refine
        self.refine_scale = jnp.asarray(self.urban.default_params.refine_scale, jnp.float32)

    def init_carry(self, num_agents: int) -> tuple[Any, Any]:
        refine = None if self.refine is None else self.refine.init_carry(num_agents)
        return self.coarse.init_carry(num_agents), refine

    def reset_carry(self, carry: Any, done: Array) -> Any:
        c, r = carry
        r = None if self.refine is None else self.refine.reset_carry(r, done)
        return self.coarse.reset_carry(c, done), r

    def options(self, key: Array, obs: Array, carry: Any) -> tuple[Array, Any]:
        """``(N,)`` int options of the coarse module and its new carry."""
        raw, carry = self.coarse.act_raw(key, obs, carry)
        raw = jnp.asarray(raw)
        return raw.reshape(raw.shape[0], -1)[:, 0].astype(jnp.int32), carry

    def act(self, key: Array, obs: Array, carry: Any) -> tuple[Array, Any]:
        k_coarse, k_refine = jax.random.split(key)
        c_carry, r_carry = carry
        option, c_carry = self.options(k_coarse, obs, c_carry)
        local = obs[:, : self.local_dim]
        cmd = coarse_command(option_block(local, self.m), option)
        if self.refine is None:
            return cmd, (c_carry, r_carry)
        refine_in = jnp.concatenate([local[:, :-2], cmd], axis=1)
        delta, r_carry = self.refine.act(k_refine, refine_in, r_carry)
        return refined(cmd, delta, self.refine_scale), (c_carry, r_carry)


def make_urban_hier(
    env: MultiAgentEnv, *, coarse: Policy | str, refine: Policy | str | None = None
) -> UrbanHierarchical:
    """``urban_hier``: the hierarchical policy from modules (Policy instances; a run directory is
    loaded into one by :func:`stigmax.training.make_policy`)."""
    checked_env(env, UrbanHierarchical.name)

    def module(arg: str, value: Any) -> Policy | None:
        if value is None or isinstance(value, Policy):
            return value
        raise ValueError(
            f"urban_hier {arg} = {value!r} is not allowed; allowed: a Policy instance or the "
            "directory of a trained run"
        )

    return UrbanHierarchical(env, module("coarse", coarse), module("refine", refine))


register_policy(NearestWaypoint.name, NearestWaypoint)
register_policy(NearestOption.name, NearestOption)
register_policy(PriorityPlanner.name, PriorityPlanner)
register_policy(BDIAgent.name, BDIAgent)
register_policy(UrbanHierarchical.name, make_urban_hier)

__all__ = [
    "BDIAgent",
    "BDICarry",
    "NearestOption",
    "NearestWaypoint",
    "PriorityPlanner",
    "UrbanHierarchical",
    "checked_env",
    "make_urban_hier",
]
