"""The modular foraging controller of ``boxes-v0`` (:class:`BoxesFSM`) and its modules.

Every controller reads only its robot's own 31 features, except PSO's shared global best, and
answers ``(left, right)`` wheel fractions. The phases, the modules and the registered swarms:
``docs/scenarios/boxes.md``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from stigmax.core.env import MultiAgentEnv
from stigmax.core.kinematics import wrap_angle
from stigmax.core.policy import Policy, register_policy
from stigmax.scenarios.boxes.env import BoxesEnv
from stigmax.scenarios.boxes.types import LIGHT_ANGLES, NUM_OBS, OBS

Array = jax.Array

SEARCHING, GRIPPING, WAITING, TRANSPORTING, RELEASING = range(5)
PHASE_NAMES = ("searching", "gripping", "waiting", "transporting", "releasing")
"""Names of the phase codes, index = code (for legends and logs)."""

LIGHT = slice(OBS["light_0"], OBS["light_7"] + 1)
PROX = slice(OBS["prox_0"], OBS["prox_7"] + 1)
_ANGLES = np.asarray(LIGHT_ANGLES, np.float32)
# Avoidance: how much each proximity sensor steers (front pair most, back pair not at all), and to
# which side (away from the sensor: a sensor on the right, negative angle, turns left).
_AVOID_WEIGHT = np.array([1.0, 0.7, 0.3, 0.0, 0.0, 0.3, 0.7, 1.0], np.float32)
_AVOID_SIDE = -np.sign(np.sin(_ANGLES)).astype(np.float32)
_EPS = 1e-6


def checked_env(env: MultiAgentEnv, name: str) -> BoxesEnv:
    """The unwrapped ``boxes-v0`` env, or a ValueError naming the policy and the env."""
    unwrapped = getattr(env, "unwrapped", env)
    if not isinstance(unwrapped, BoxesEnv):
        raise ValueError(
            f"policy {name!r} supports boxes-v0 only, got {getattr(env, 'env_id', env)!r}"
        )
    width = env.observation_space().shape[-1]
    if width != NUM_OBS:
        raise ValueError(
            f"policy {name!r} needs the plain {NUM_OBS}-feature observation of boxes-v0, got "
            f"{width} features (unwrap observation wrappers first)"
        )
    return unwrapped


def wheel_action(forward: Array, turn: Array, turn_scale: float) -> Array:
    """``(N, 2)`` ``(left, right)`` wheel fractions for a forward speed and a turn rate.

    ``forward`` is a fraction of ``v_max`` (≥ 0: the env has no reverse), ``turn`` a fraction of
    ``omega_max`` (positive = left), ``turn_scale`` = ``omega_max·wheel_base / (2·v_max)``, the
    half wheel difference of a full turn. The forward part is capped at ``1 − |d|`` so that the
    clip to [−1, 1] never eats the turn: steering wins over speed.
    """
    d = jnp.clip(turn * turn_scale, -1.0, 1.0)
    f = jnp.clip(forward, 0.0, jnp.maximum(1.0 - jnp.abs(d), 0.0))
    return jnp.clip(jnp.stack([f - d, f + d], axis=-1), -1.0, 1.0)


def avoidance(
    prox: Array, light: Array | None = None, front_gain: float = 1.0
) -> tuple[Array, Array]:
    """Braitenberg avoidance from the 8 proximity readings: ``(turn, front)``, both ``(N,)``.

    ``turn`` (positive = left) steers away from the side with high readings, the front pair
    weighing most. A head-on obstacle reads about equally on both sides and would cancel out, so
    the front reading ``front`` (max of the front pair) adds a turn toward the side already
    favoured (left on a tie). Callers slow down by ``front`` too. With ``light`` given, a sensor
    that also reads bright light sees a box, the thing being searched for, and is discounted by
    ``1 − light``: avoiding boxes would keep a searcher from ever getting close enough to grip.
    """
    p = prox if light is None else prox * jnp.clip(1.0 - light, 0.0, 1.0)
    turn = p @ jnp.asarray(_AVOID_WEIGHT * _AVOID_SIDE)
    front = jnp.maximum(p[:, 0], p[:, 7])
    turn = turn + jnp.where(turn >= 0.0, 1.0, -1.0) * front_gain * front
    return jnp.clip(turn, -1.0, 1.0), front


class _BoxesModule(Policy):
    """Shared plumbing: the env check and the env's kinematic constants."""

    def __init__(self, env: MultiAgentEnv) -> None:
        super().__init__(env)
        self.boxes_env = checked_env(env, self.name)
        p = self.boxes_env.default_params
        self.arena_size = float(self.boxes_env.config.arena_size)
        self.v_max = float(p.v_max)
        self.omega_max = float(p.omega_max)
        self.wheel_base = float(p.wheel_base)
        self.turn_scale = self.omega_max * self.wheel_base / (2.0 * self.v_max)


# ------------------------------------------------------------------------------------ search
class ScriptedSearch(_BoxesModule):
    """Phototaxis toward the brightest direction, a random wander in the dark, and avoidance.

    * **Phototaxis**: the light direction is the bearing of the readings summed as vectors along
      the sensor directions, i.e. the brighter side, the front pair (closest to the heading)
      steering finest; a light behind the robot gives a bearing near ±π and a full turn. The turn
      is ``clip(turn_gain·bearing, −1, 1)``, the forward speed ``speed·max(cos bearing, 0)``:
      turn first, then drive.
    * **Wander**: when the brightest reading is below ``light_floor`` (no box in sight: the
      readings are noise), a correlated random walk: forward at ``speed`` with a turn rate that is
      redrawn uniformly in ``±wander_turn`` with probability ``wander_change`` per step (drawn
      from ``key``) and kept in between. The carry is that turn rate, ``(N,)``.
    * **Avoidance** (:func:`avoidance`, bright sensors discounted) is added to the turn, and the
      forward speed shrinks by the front reading.
    """

    name = "boxes_search_scripted"

    def __init__(
        self,
        env: MultiAgentEnv,
        *,
        speed: float = 0.8,
        turn_gain: float = 1.5,
        light_floor: float = 0.05,
        wander_turn: float = 0.5,
        wander_change: float = 0.05,
        avoid_gain: float = 1.0,
    ) -> None:
        super().__init__(env)
        self.speed = float(speed)
        self.turn_gain = float(turn_gain)
        self.light_floor = float(light_floor)
        self.wander_turn = float(wander_turn)
        self.wander_change = float(wander_change)
        self.avoid_gain = float(avoid_gain)

    def init_carry(self, num_agents: int) -> Array:
        """The wander turn rate per robot: zeros (start straight)."""
        return jnp.zeros((num_agents,), jnp.float32)

    def act(self, key: Array, obs: Array, carry: Array) -> tuple[Array, Array]:
        n = obs.shape[0]
        light = obs[:, LIGHT]
        angles = jnp.asarray(_ANGLES)
        bearing = jnp.arctan2(light @ jnp.sin(angles), light @ jnp.cos(angles))
        seen = jnp.max(light, axis=1) > self.light_floor

        k_change, k_turn = jax.random.split(key)
        change = jax.random.uniform(k_change, (n,)) < self.wander_change
        fresh = jax.random.uniform(k_turn, (n,), minval=-self.wander_turn, maxval=self.wander_turn)
        wander = jnp.where(change, fresh, carry)

        turn = jnp.where(seen, jnp.clip(self.turn_gain * bearing, -1.0, 1.0), wander)
        forward = jnp.where(seen, self.speed * jnp.maximum(jnp.cos(bearing), 0.0), self.speed)
        a_turn, front = avoidance(obs[:, PROX], light)
        turn = jnp.clip(turn + self.avoid_gain * a_turn, -1.0, 1.0)
        forward = forward * (1.0 - front)
        return wheel_action(forward, turn, self.turn_scale), wander


class PSOCarry(NamedTuple):
    """PSO memory per robot (all on axis 0): the particle velocity and the personal and the
    (received copy of the) global best, positions in metres."""

    vel: Array  # (N, 2) m/s
    pbest_pos: Array  # (N, 2)
    pbest_fit: Array  # (N,)
    gbest_pos: Array  # (N, 2): the same row for every robot, the shared best
    gbest_fit: Array  # (N,)


class PSOSearch(_BoxesModule):
    """Particle swarm search, the document's comparison baseline (section 3.4, Algorithm 1, eq. 8–9).

    Each robot is a particle at its GPS position ``x`` (``pos_x, pos_y`` × arena size) with
    fitness = its brightest light reading. It keeps a personal best (position and fitness); the
    swarm shares a global best, the best personal best over the robots that are searching (not
    attached to a box). That max over robots is the one piece of communication in the boxes
    controllers: it is the document's "sharing information about individual successes", a
    broadcast of each robot's best reading and where it was made. Every step::

        v ← w·v + c1·r1·(pbest − x) + c2·r2·(gbest − x),   |v| clipped to v_max,

    with ``r1, r2 ~ U(0, 1)`` per component, drawn from ``key``.

    Bests decay: every step both fitnesses are multiplied by ``best_decay`` (default 0.995, a
    half-life of about 140 steps) before the comparison with the current reading. Boxes move,
    are collected or are picked up (a carried box goes dark), so a best is a memory of where light
    *was*; without forgetting, the swarm would keep converging on an empty spot forever. A decayed
    best is replaced by any current reading above it.

    Robots that are attached (carrying, or waiting on a big box) neither update their bests nor
    contribute to the global best: their readings say nothing about free boxes. When no robot's
    best is above ``light_floor`` there is nothing to be attracted to (the readings are noise), and
    the velocity is instead pointed along the heading, turned by a random angle within
    ``±explore_turn``: a random walk until someone sees light.

    Wheels (eq. 8–9): with ``err`` the angle from the heading to ``v``,

    * ``V = v_max·max(cos err, 0)``, the linear velocity (drive when roughly facing ``v``);
    * ``W = k_turn·err``, the turning velocity (m/s of wheel speed per radian);
    * ``V_r, V_l``: avoidance speeds, ``±turn − front`` of :func:`avoidance` (away from the
      obstacle, braking for one ahead) scaled by ``avoid_gain·v_max``;
    * ``right = V + W + V_r``, ``left = V − W + V_l``, divided by ``v_max`` and clipped to [−1, 1].

    The document prints ``+W`` in both eq. 8 and eq. 9; a turning term with the same sign on both
    wheels only changes the speed and cannot turn the robot, so it is ``−W`` on the left wheel here.
    """

    name = "boxes_search_pso"

    def __init__(
        self,
        env: MultiAgentEnv,
        *,
        w: float = 0.7,
        c1: float = 1.5,
        c2: float = 1.5,
        best_decay: float = 0.995,
        k_turn: float | None = None,
        avoid_gain: float = 0.5,
        light_floor: float = 0.05,
        explore_turn: float = 0.3,
    ) -> None:
        super().__init__(env)
        self.w, self.c1, self.c2 = float(w), float(c1), float(c2)
        self.best_decay = float(best_decay)
        # Default: an error of 1 rad turns at omega_max (the wheel difference 2W = omega·wheel_base).
        self.k_turn = 0.5 * self.omega_max * self.wheel_base if k_turn is None else float(k_turn)
        self.avoid_gain = float(avoid_gain)
        self.light_floor = float(light_floor)
        self.explore_turn = float(explore_turn)
        if not 0.0 < self.best_decay <= 1.0:
            raise ValueError(
                f"boxes_search_pso best_decay = {best_decay} is not allowed; allowed: (0, 1]"
            )

    def init_carry(self, num_agents: int) -> PSOCarry:
        """At rest, with bests of fitness −1 (below any reading, so the first step replaces them)."""
        z2 = jnp.zeros((num_agents, 2), jnp.float32)
        low = jnp.full((num_agents,), -1.0, jnp.float32)
        return PSOCarry(vel=z2, pbest_pos=z2, pbest_fit=low, gbest_pos=z2, gbest_fit=low)

    def update_bests(self, obs: Array, carry: PSOCarry) -> PSOCarry:
        """The carry with decayed, then updated personal and global bests (velocity untouched)."""
        x = obs[:, OBS["pos_x"] : OBS["pos_y"] + 1] * self.arena_size
        fit = jnp.max(obs[:, LIGHT], axis=1)
        searching = obs[:, OBS["attached"]] < 0.5
        p_fit = carry.pbest_fit * self.best_decay
        better = searching & (fit >= p_fit)
        p_fit = jnp.where(better, fit, p_fit)
        p_pos = jnp.where(better[:, None], x, carry.pbest_pos)
        # The shared channel: the best personal best among the searching robots.
        masked = jnp.where(searching, p_fit, -jnp.inf)
        best = jnp.argmax(masked)
        any_searching = jnp.any(searching)
        g_fit = jnp.where(any_searching, p_fit[best], carry.gbest_fit * self.best_decay)
        g_pos = jnp.where(any_searching, p_pos[best], carry.gbest_pos[0])
        n = obs.shape[0]
        return carry._replace(
            pbest_pos=p_pos,
            pbest_fit=p_fit,
            gbest_pos=jnp.broadcast_to(g_pos, (n, 2)),
            gbest_fit=jnp.broadcast_to(g_fit, (n,)),
        )

    def act(self, key: Array, obs: Array, carry: PSOCarry) -> tuple[Array, PSOCarry]:
        n = obs.shape[0]
        carry = self.update_bests(obs, carry)
        x = obs[:, OBS["pos_x"] : OBS["pos_y"] + 1] * self.arena_size
        heading = jnp.arctan2(obs[:, OBS["heading_sin"]], obs[:, OBS["heading_cos"]])

        k1, k2, k3 = jax.random.split(key, 3)
        r1 = jax.random.uniform(k1, (n, 2))
        r2 = jax.random.uniform(k2, (n, 2))
        v = (
            self.w * carry.vel
            + self.c1 * r1 * (carry.pbest_pos - x)
            + self.c2 * r2 * (carry.gbest_pos - x)
        )
        # Nothing seen by anyone: explore along the heading, slightly randomised.
        h = heading + jax.random.uniform(
            k3, (n,), minval=-self.explore_turn, maxval=self.explore_turn
        )
        explore = self.v_max * jnp.stack([jnp.cos(h), jnp.sin(h)], axis=1)
        v = jnp.where((carry.gbest_fit > self.light_floor)[:, None], v, explore)
        speed = jnp.linalg.norm(v, axis=1, keepdims=True)
        v = v * jnp.minimum(1.0, self.v_max / jnp.maximum(speed, _EPS))

        err = wrap_angle(jnp.arctan2(v[:, 1], v[:, 0]) - heading)
        lin = self.v_max * jnp.maximum(jnp.cos(err), 0.0)
        turning = self.k_turn * err
        a_turn, front = avoidance(obs[:, PROX], obs[:, LIGHT])
        v_r = self.avoid_gain * self.v_max * (a_turn - front)
        v_l = self.avoid_gain * self.v_max * (-a_turn - front)
        right = lin + turning + v_r
        left = lin - turning + v_l
        wheels = jnp.clip(jnp.stack([left, right], axis=1) / self.v_max, -1.0, 1.0)
        return wheels, carry._replace(vel=v)


# --------------------------------------------------------------------------------- transport
class ScriptedTransport(_BoxesModule):
    """P-control on the nest bearing, with partner-keeping on a big box.

    The bearing ``b = atan2(nest_sin, nest_cos)`` gives the turn ``clip(turn_gain·b, −1, 1)`` and
    the forward speed ``speed·max(cos b, 0) + floor`` (the floor keeps a robot that faces away
    moving on a small arc instead of spinning in place, which would stall a pair).

    On a big box (``partner`` = 1) the two carriers must keep their body gap below
    ``carry_max_gap`` or the box drops. Both run this controller, so the one ahead waits and the
    one behind catches up: with the gap ``g`` in metres and the env's pair range
    ``[pair_gap_lo, pair_gap_hi]``, ``excess = clip((g − lo) / (hi − lo), 0, 1)``; a robot whose
    partner is behind (``partner_cos < 0``) multiplies its speed by ``1 − excess``, one whose
    partner is ahead by ``1 + catch_up·excess``. ``speed`` is below 1 so that there is room to
    speed up.

    Avoidance (:func:`avoidance`) is added except on the side of the partner when there is one:
    the partner is always in proximity range and steering away from it would pull the pair apart.
    """

    name = "boxes_transport_scripted"

    def __init__(
        self,
        env: MultiAgentEnv,
        *,
        speed: float = 0.7,
        floor: float = 0.1,
        turn_gain: float = 1.5,
        catch_up: float = 0.4,
        avoid_gain: float = 0.5,
    ) -> None:
        super().__init__(env)
        p = self.boxes_env.default_params
        self.speed = float(speed)
        self.floor = float(floor)
        self.turn_gain = float(turn_gain)
        self.catch_up = float(catch_up)
        self.avoid_gain = float(avoid_gain)
        self.carry_max_gap = float(p.carry_max_gap)
        self.pair_gap_lo = float(p.pair_gap_lo)
        self.pair_gap_hi = float(p.pair_gap_hi)

    def act(self, key: Array, obs: Array, carry: Any) -> tuple[Array, Any]:
        bearing = jnp.arctan2(obs[:, OBS["nest_sin"]], obs[:, OBS["nest_cos"]])
        turn = jnp.clip(self.turn_gain * bearing, -1.0, 1.0)
        forward = self.speed * jnp.maximum(jnp.cos(bearing), 0.0) + self.floor

        paired = obs[:, OBS["partner"]] > 0.5
        gap = obs[:, OBS["partner_gap"]] * self.carry_max_gap
        span = max(self.pair_gap_hi - self.pair_gap_lo, _EPS)
        excess = jnp.clip((gap - self.pair_gap_lo) / span, 0.0, 1.0)
        behind = obs[:, OBS["partner_cos"]] < 0.0
        factor = jnp.where(behind, 1.0 - excess, 1.0 + self.catch_up * excess)
        forward = jnp.where(paired, forward * factor, forward)

        # Mask the proximity sensors facing the partner (within ±π/2 of its bearing).
        partner_bearing = jnp.arctan2(obs[:, OBS["partner_sin"]], obs[:, OBS["partner_cos"]])
        facing = jnp.cos(jnp.asarray(_ANGLES)[None] - partner_bearing[:, None]) > 0.0
        prox = jnp.where(paired[:, None] & facing, 0.0, obs[:, PROX])
        a_turn, front = avoidance(prox)
        turn = jnp.clip(turn + self.avoid_gain * a_turn, -1.0, 1.0)
        forward = forward * (1.0 - self.avoid_gain * front)
        return wheel_action(forward, turn, self.turn_scale), carry


# ----------------------------------------------------------------------------------------- FSM
class FSMCarry(NamedTuple):
    """Per-robot FSM memory: the phase, the release countdown and both modules' carries."""

    phase: Array  # (N,) int32, one of SEARCHING … RELEASING
    countdown: Array  # (N,) int32, RELEASING steps left after this one
    search: Any
    transport: Any


def phase_of(carry: FSMCarry) -> Array:
    """``(N,)`` int32: the phase each robot acted in at the last step (``SEARCHING`` at the start)."""
    return carry.phase


class BoxesFSM(Policy):
    """The document's modular controller (fig. 2) per robot, with pluggable search and transport.

    Each step the phase follows from the robot's own observation and its previous phase, first
    match wins:

    1. ``attached`` and (not ``big`` or ``partner``) → ``TRANSPORTING``: the transport module.
    2. ``attached`` and ``big``, no partner → ``WAITING``: wheels (0, 0) (the env anchors a lone
       gripper of a big box anyway; stopping keeps it facing the box).
    3. not attached, the previous phase was ``TRANSPORTING`` and the robot is near the nest
       (within ``nest_radius + carry_max_gap`` of its centre: the env delivered the box) →
       ``RELEASING`` for ``release_steps`` steps, then on. Releasing is scripted: turn until the
       nest is behind, then drive away, so the freed robot leaves the nest instead of searching
       in it. (A box lost far from the nest, a big box whose carriers drifted apart, is not a
       release: the robot goes straight back to gripping it.)
    4. not attached and ``max(light_0, light_7) > find_threshold`` (a box right in front) →
       ``GRIPPING``: steer toward the brighter front sensor (turn ``grip_gain·(light_7 −
       light_0)``) at ``grip_speed``; when the brightest sensor is a side or back one, rotate in
       place toward it. The env grips when the box is close and ahead.
    5. otherwise ``SEARCHING``: the search module.

    Both modules act on every step, whatever the phase, and their carries advance every step, so
    stateful modules (PSO's bests, a recurrent network's state) keep their memory through the
    other phases; the phase picks which action is used (``jnp.where``). The carry is
    :class:`FSMCarry`; :func:`phase_of` reads the phase.
    """

    name = "boxes_fsm"

    def __init__(
        self,
        env: MultiAgentEnv,
        search: Policy,
        transport: Policy,
        release_steps: int = 15,
        grip_speed: float = 0.5,
        grip_gain: float = 4.0,
        turn_gain: float = 1.5,
    ) -> None:
        super().__init__(env)
        self.boxes_env = checked_env(env, self.name)
        for arg, module in (("search", search), ("transport", transport)):
            if not isinstance(module, Policy):
                raise ValueError(
                    f"{self.name} {arg} = {module!r} is not allowed; allowed: a Policy instance"
                )
        if int(release_steps) < 0:
            raise ValueError(
                f"{self.name} release_steps = {release_steps} is not allowed; allowed: >= 0"
            )
        self.search = search
        self.transport = transport
        self.release_steps = int(release_steps)
        self.grip_speed = float(grip_speed)
        self.grip_gain = float(grip_gain)
        self.turn_gain = float(turn_gain)
        p = self.boxes_env.default_params
        # Read as arrays: the params are jnp values (traced ones in a jitted caller).
        self.find_threshold = jnp.asarray(p.find_threshold, jnp.float32)
        arena = float(self.boxes_env.config.arena_size)
        self.release_distance = (
            jnp.asarray(p.nest_radius, jnp.float32) + jnp.asarray(p.carry_max_gap, jnp.float32)
        ) / arena
        v_max, omega_max, wheel_base = float(p.v_max), float(p.omega_max), float(p.wheel_base)
        self.turn_scale = omega_max * wheel_base / (2.0 * v_max)

    def init_carry(self, num_agents: int) -> FSMCarry:
        """Everyone searching, no countdown, both modules' initial carries."""
        return FSMCarry(
            phase=jnp.full((num_agents,), SEARCHING, jnp.int32),
            countdown=jnp.zeros((num_agents,), jnp.int32),
            search=self.search.init_carry(num_agents),
            transport=self.transport.init_carry(num_agents),
        )

    def next_phase(self, obs: Array, carry: FSMCarry) -> tuple[Array, Array]:
        """``(phase, countdown)`` for this step from the observation and the previous carry."""
        attached = obs[:, OBS["attached"]] > 0.5
        big = obs[:, OBS["big"]] > 0.5
        partner = obs[:, OBS["partner"]] > 0.5
        front_light = jnp.maximum(obs[:, OBS["light_0"]], obs[:, OBS["light_7"]])
        at_nest = obs[:, OBS["nest_distance"]] <= self.release_distance
        prev, left = carry.phase, carry.countdown

        start_release = (prev == TRANSPORTING) & at_nest & (self.release_steps > 0)
        go_on_release = (prev == RELEASING) & (left > 0)
        releasing = ~attached & (start_release | go_on_release)
        phase = jnp.where(
            attached,
            jnp.where(big & ~partner, WAITING, TRANSPORTING),
            jnp.where(
                releasing,
                RELEASING,
                jnp.where(front_light > self.find_threshold, GRIPPING, SEARCHING),
            ),
        ).astype(jnp.int32)
        countdown = jnp.where(
            releasing, jnp.where(start_release, self.release_steps - 1, left - 1), 0
        ).astype(jnp.int32)
        return phase, countdown

    def grip_action(self, obs: Array) -> Array:
        """Approach the box: steer on the front pair's difference, or rotate toward the brightest."""
        light = obs[:, LIGHT]
        brightest = jnp.argmax(light, axis=1)
        in_front = (brightest == 0) | (brightest == 7)
        steer = jnp.clip(self.grip_gain * (light[:, 7] - light[:, 0]), -1.0, 1.0)
        rotate = jnp.sign(jnp.asarray(_ANGLES)[brightest])
        turn = jnp.where(in_front, steer, rotate)
        forward = jnp.where(in_front, self.grip_speed, 0.0)
        return wheel_action(forward, turn, self.turn_scale)

    def release_action(self, obs: Array) -> Array:
        """Leave the nest: turn until it is behind, then drive away from it."""
        away = wrap_angle(jnp.arctan2(obs[:, OBS["nest_sin"]], obs[:, OBS["nest_cos"]]) + jnp.pi)
        turn = jnp.clip(self.turn_gain * away, -1.0, 1.0)
        return wheel_action(jnp.maximum(jnp.cos(away), 0.0), turn, self.turn_scale)

    def act(self, key: Array, obs: Array, carry: FSMCarry) -> tuple[Array, FSMCarry]:
        k_search, k_transport = jax.random.split(key)
        a_search, c_search = self.search.act(k_search, obs, carry.search)
        a_transport, c_transport = self.transport.act(k_transport, obs, carry.transport)
        phase, countdown = self.next_phase(obs, carry)

        actions = jnp.stack(
            [
                jnp.asarray(a_search, jnp.float32),
                self.grip_action(obs),
                jnp.zeros_like(a_search, jnp.float32),
                jnp.asarray(a_transport, jnp.float32),
                self.release_action(obs),
            ]
        )  # (5, N, 2), indexed by the phase code
        chosen = jnp.take_along_axis(actions, phase[None, :, None], axis=0)[0]
        return chosen, FSMCarry(phase, countdown, c_search, c_transport)


# ---------------------------------------------------------------------------------- registry
SEARCH_MODULES: dict[str, type[Policy]] = {
    ScriptedSearch.name: ScriptedSearch,
    PSOSearch.name: PSOSearch,
}
TRANSPORT_MODULES: dict[str, type[Policy]] = {ScriptedTransport.name: ScriptedTransport}


def _module(env: MultiAgentEnv, arg: str, value: Any, table: dict[str, type[Policy]]) -> Policy:
    """A module Policy from a Policy or a registered module name (a trained run directory is
    loaded into a Policy by :func:`stigmax.training.make_policy` before it gets here)."""
    if isinstance(value, Policy):
        return value
    if isinstance(value, str) and value in table:
        return table[value](env)
    raise ValueError(
        f"boxes_fsm {arg} = {value!r} is not allowed; allowed: a Policy instance, one of "
        f"{', '.join(sorted(table))}, or the directory of a trained run"
    )


def make_boxes_fsm(
    env: MultiAgentEnv,
    *,
    search: Policy | str = ScriptedSearch.name,
    transport: Policy | str = ScriptedTransport.name,
    **kwargs: Any,
) -> BoxesFSM:
    """``boxes_fsm``: the FSM with the given modules (Policy instances, module names or run dirs);
    other keyword arguments go to :class:`BoxesFSM`."""
    checked_env(env, BoxesFSM.name)
    return BoxesFSM(
        env,
        _module(env, "search", search, SEARCH_MODULES),
        _module(env, "transport", transport, TRANSPORT_MODULES),
        **kwargs,
    )


def _swarm(search: type[Policy]) -> Callable[..., BoxesFSM]:
    def factory(env: MultiAgentEnv, **kwargs: Any) -> BoxesFSM:
        checked_env(env, BoxesFSM.name)
        return BoxesFSM(env, search(env), ScriptedTransport(env), **kwargs)

    return factory


register_policy("boxes_scripted", _swarm(ScriptedSearch))
register_policy("boxes_pso", _swarm(PSOSearch))
register_policy("boxes_fsm", make_boxes_fsm)
for _cls in (ScriptedSearch, PSOSearch, ScriptedTransport):
    register_policy(_cls.name, _cls)

__all__ = [
    "GRIPPING",
    "PHASE_NAMES",
    "RELEASING",
    "SEARCHING",
    "TRANSPORTING",
    "WAITING",
    "BoxesFSM",
    "FSMCarry",
    "PSOCarry",
    "PSOSearch",
    "ScriptedSearch",
    "ScriptedTransport",
    "avoidance",
    "checked_env",
    "make_boxes_fsm",
    "phase_of",
    "wheel_action",
    "wrap_angle",
]
