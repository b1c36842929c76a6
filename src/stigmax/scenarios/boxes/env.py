"""``boxes-v0``: modular dynamic foraging with small, big and moving boxes (seeds/001).

The env class and its registration; the pieces live beside it (:mod:`.types`, :mod:`.mechanics`,
:mod:`.dynamics`, :mod:`.observation`, :mod:`.reward`, :mod:`.metrics`). The design, its sources
and the document's numbers: ``docs/scenarios/boxes.md``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stigmax.core import kinematics
from stigmax.core.env import MultiAgentEnv, StepOut
from stigmax.core.registry import register
from stigmax.core.spaces import Box
from stigmax.scenarios.boxes.dynamics import (
    push_apart,
    spawn_free,
    spawn_transport,
    wander_boxes,
    wheel_command,
)
from stigmax.scenarios.boxes.mechanics import (
    all_home,
    box_radius,
    carry_layout,
    delivered_boxes,
    drop_pairs,
    grip_boxes,
    grippers,
    nest_of,
    random_spots,
    release,
    replace_transported,
)
from stigmax.scenarios.boxes.metrics import metrics as episode_metrics
from stigmax.scenarios.boxes.metrics import record_deliveries
from stigmax.scenarios.boxes.observation import global_state as critic_state
from stigmax.scenarios.boxes.observation import light_readings, noisy, observe
from stigmax.scenarios.boxes.reward import nest_terms, step_reward
from stigmax.scenarios.boxes.types import (
    DELIVERED,
    FREE,
    HELD,
    LIGHT_ANGLES,
    NUM_GLOBAL,
    NUM_OBS,
    OBS,
    OBS_FEATURES,
    TASKS,
    UNUSED,
    BoxesConfig,
    BoxesParams,
    BoxesState,
)

Array = jax.Array


class BoxesEnv(MultiAgentEnv[BoxesState, BoxesParams]):
    """E-puck-like robots grip light-emitting boxes and carry them to a nest (seeds/001).

    ``N = num_agents`` differential-drive robots in a walled ``arena_size`` square (m) with a nest
    disc; ``B = max_boxes`` box slots, ``num_boxes`` in play, the first ``num_big_boxes`` big (two
    robots must grip one together). The env holds the physical rules (gripping on contact, the
    anchored wait at a big box, release at the nest); which behaviour drives a robot when is the
    controller's business (:mod:`.baselines`). ``task`` (static) is the whole task ("forage") or
    one module's sub-task ("search", "transport"); the observation is the same in all three.
    Light model, mechanics, rewards and defaults: ``docs/scenarios/boxes.md``.

    - observation: ``(N, 31)`` float32 (:data:`OBS_FEATURES`, indices in :data:`OBS`): 8 light
      readings in [0, 1], 8 IR proximity readings, nest distance / arena_size and bearing (sin,
      cos), position / arena_size, heading (sin, cos), attached, big, partner, partner gap /
      carry_max_gap and bearing (sin, cos), last v / v_max and ω / omega_max.
    - action: ``(N, 2)`` float32 in [−1, 1]: left and right wheel speed as fractions of
      ``v_max``; ``v`` is clipped to ``[0, v_max]`` (no reverse), ``ω`` to ``±omega_max``.
    - reward: ``(N,)`` float32: "search" eq. 1–2 (front light gain plus ``find_reward``);
      "transport" eq. 3–7 (nest progress, in-nest bonus, ``cos α``, pair spacing) while carrying;
      "forage" the search reward while free-handed, the transport reward while carrying, 0 while
      waiting, plus ``delivery_reward`` to each carrier on delivery.
    - global state: ``(N, 39)`` float32: the noise-free observation, shares of boxes home, free and
      held, time / max_steps, mean robot position (2), vector to the nearest emitting box (2).
    - episode: "forage" terminates when every box in play is home (never with ``respawn``);
      ``truncated`` at ``max_steps``. ``info["metrics"]`` holds the document's table 2.
    - state: :class:`BoxesState`
        - pos ``(N, 2)``, heading, lin_vel, ang_vel, path ``(N,)`` float32
        - grip ``(N,)`` int32: the box slot gripped, −1 for none
        - box_pos ``(B, 2)``, box_heading ``(B,)`` float32, box_big ``(B,)`` bool
        - box_status ``(B,)`` int32: :data:`FREE`, :data:`HELD`, :data:`DELIVERED`, :data:`UNUSED`
        - delivery_time, delivery_path ``(B,)`` float32 (−1 until the slot's first delivery)
        - prev_light ``(N, 2)``, prev_nest ``(N,)``: last step's eq. 1 and eq. 4 references
        - last_obs ``(N, 31)``: the noise-free observation; in_contact ``(N,)``; episode tallies

    ```python
    import jax
    import stigmax

    env = stigmax.make("boxes-v0", num_agents=4, num_boxes=4, num_big_boxes=1)
    key = jax.random.key(0)
    obs, state = jax.jit(env.reset)(key)
    actions = env.action_space().sample(key, env.num_agents)
    obs, state, reward, terminated, truncated, info = jax.jit(env.step)(key, state, actions)
    assert obs.shape == (4, 31) and reward.shape == (4,)
    print(info["metrics"]["items_delivered"])
    ```
    """

    env_id = "boxes-v0"
    nan_metrics = ("time_item_", "path_item_")
    default_metric = "items_delivered"

    def __init__(self, **overrides: Any):
        self._configure(BoxesConfig, BoxesParams, overrides)

    @property
    def num_agents(self) -> int:
        return self.config.num_agents

    def check_params(self, params: BoxesParams) -> None:
        c = self.config
        n_box, n_big = params.num_boxes, params.num_big_boxes
        if isinstance(n_box, int) and n_box > c.max_boxes:
            raise ValueError(
                f"{self.env_id}: 'num_boxes' = {n_box} is out of range; allowed: "
                f"0 <= num_boxes <= max_boxes ({c.max_boxes})"
            )
        lo_n = params.min_boxes
        if isinstance(lo_n, int) and isinstance(n_box, int) and lo_n > n_box:
            raise ValueError(
                f"{self.env_id}: 'min_boxes' = {lo_n} must not exceed 'num_boxes' = {n_box}"
            )
        if isinstance(n_big, int) and isinstance(n_box, int) and n_big > n_box:
            raise ValueError(
                f"{self.env_id}: 'num_big_boxes' = {n_big} must not exceed 'num_boxes' = {n_box}"
            )
        if isinstance(n_big, int) and n_big > 0 and c.num_agents < 2 and c.task != "search":
            raise ValueError(
                f"{self.env_id}: 'num_big_boxes' = {n_big} needs num_agents >= 2 (a big box takes "
                f"two robots), got num_agents = {c.num_agents}"
            )
        if c.task == "transport" and isinstance(n_big, int):
            pairs = min(n_big, c.num_agents // 2)
            need = pairs + c.num_agents - 2 * pairs
            if need > c.max_boxes:
                raise ValueError(
                    f"{self.env_id}: task 'transport' grips one box per robot or pair, "
                    f"{need} boxes, but max_boxes = {c.max_boxes}; allowed: max_boxes >= {need}"
                )
        lo, hi = params.pair_gap_lo, params.pair_gap_hi
        if isinstance(lo, float) and isinstance(hi, float) and lo > hi:
            raise ValueError(
                f"{self.env_id}: 'pair_gap_lo' = {lo} must not exceed 'pair_gap_hi' = {hi}"
            )
        for name in ("nest_x", "nest_y"):
            v = getattr(params, name)
            if isinstance(v, float) and not 0.0 <= v <= c.arena_size:
                raise ValueError(
                    f"{self.env_id}: '{name}' = {v} lies outside the arena; allowed: "
                    f"0 <= {name} <= arena_size ({c.arena_size})"
                )

    def observation_space(self, params: BoxesParams | None = None) -> Box:
        return Box(low=-np.inf, high=np.inf, shape=(NUM_OBS,))

    def action_space(self, params: BoxesParams | None = None) -> Box:
        return Box(low=-1.0, high=1.0, shape=(2,))

    def light_readings(
        self,
        pos: Array,
        heading: Array,
        box_pos: Array,
        emit: Array,
        intensity: Array,
        box_radius: Array,
        params: BoxesParams,
    ) -> Array:
        """Noise-free normalized light readings ``(N, 8)`` (:func:`.observation.light_readings`)."""
        return light_readings(pos, heading, box_pos, emit, intensity, box_radius, params)

    def _observe(self, state: BoxesState, params: BoxesParams) -> Array:
        """Noise-free observation ``(N, 31)`` of a state."""
        return observe(state, params, self.config.arena_size)

    def _carry_layout(
        self,
        grip: Array,
        pos: Array,
        heading: Array,
        state_box_pos: Array,
        box_big: Array,
        params: BoxesParams,
    ) -> tuple[Array, Array]:
        """Where each gripped box sits and how many grip it (:func:`.mechanics.carry_layout`)."""
        return carry_layout(grip, pos, heading, state_box_pos, box_big, params)

    def reset_env(self, key: Array, params: BoxesParams) -> tuple[Array, BoxesState]:
        c = self.config
        n, b, size = c.num_agents, c.max_boxes, c.arena_size
        k_box, k_bh, k_pos, k_head, k_noise = jax.random.split(key, 5)
        grip = jnp.full((n,), -1, jnp.int32)
        if c.task == "transport":
            grip, box_big, box_pos, pos, heading, status = spawn_transport(
                k_box, k_head, params, n, b, size
            )
        else:
            box_big, box_pos, pos, heading, status = spawn_free(
                k_box, k_pos, k_head, params, n, b, size, anywhere=c.task == "search"
            )
        zeros_i = jnp.zeros((), jnp.int32)
        state = BoxesState(
            time=zeros_i,
            alive=jnp.ones((n,), bool),
            pos=pos.astype(jnp.float32),
            heading=heading.astype(jnp.float32),
            lin_vel=jnp.zeros((n,), jnp.float32),
            ang_vel=jnp.zeros((n,), jnp.float32),
            grip=grip,
            box_pos=box_pos.astype(jnp.float32),
            box_heading=jax.random.uniform(k_bh, (b,), minval=-jnp.pi, maxval=jnp.pi),
            box_big=box_big,
            box_status=status,
            delivery_time=jnp.full((b,), -1.0, jnp.float32),
            delivery_path=jnp.full((b,), -1.0, jnp.float32),
            path=jnp.zeros((n,), jnp.float32),
            prev_light=jnp.zeros((n, 2), jnp.float32),
            prev_nest=jnp.zeros((n,), jnp.float32),
            in_contact=jnp.zeros((n,), bool),
            delivered=zeros_i,
            grips=zeros_i,
            drops=zeros_i,
            collisions=zeros_i,
            found_steps=zeros_i,
            done_time=jnp.asarray(-1.0, jnp.float32),
            last_obs=jnp.zeros((n, NUM_OBS), jnp.float32),
        )
        box_pos, _ = carry_layout(grip, state.pos, state.heading, state.box_pos, box_big, params)
        state = state.replace(box_pos=box_pos)
        obs = self._observe(state, params)
        state = state.replace(
            last_obs=obs,
            prev_light=obs[:, jnp.array([0, 7])],
            prev_nest=obs[:, OBS["nest_distance"]] * size,
        )
        return noisy(k_noise, obs, params), state

    def step_env(
        self, key: Array, state: BoxesState, actions: Array, params: BoxesParams
    ) -> StepOut:
        c = self.config
        n, b, size = c.num_agents, c.max_boxes, c.arena_size
        k_noise, k_turn, k_spot, k_head = jax.random.split(key, 4)
        radius = box_radius(state.box_big, params)
        free = state.box_status == FREE
        # 1–3. Free boxes wander; robots drive (a lone gripper of a big box is anchored); contacts.
        bp, bh = wander_boxes(k_turn, state.box_pos, state.box_heading, free, radius, params, size)
        count = grippers(state.grip, b)
        v, w, waiting = wheel_command(actions, state.grip, state.box_big, count, params)
        pos, heading = kinematics.unicycle_step(state.pos, state.heading, v, w, params.dt)
        pos, in_contact = push_apart(
            pos, state.pos, waiting, state.grip, bp, state.box_status, radius, params, size
        )
        # 4. Gripped boxes follow their carriers; a pair drifting apart drops its big box.
        box_pos, _ = carry_layout(state.grip, pos, heading, bp, state.box_big, params)
        transport = c.task == "transport"
        grip, status, dropped, partner_now, pair_gap = drop_pairs(
            state.grip, state.box_status, pos, params, keep=transport
        )
        # 5. Delivery; the transport reward reads where the carriers got to, before re-placement.
        deliver = delivered_boxes(grip, status, state.box_big, pos, params) & ~dropped  # (B,)
        delivering = jnp.any((grip[:, None] == jnp.arange(b)[None, :]) & deliver[None, :], 1)
        nest = nest_terms(pos, heading, nest_of(params))
        path = state.path + jnp.sqrt(jnp.sum((pos - state.pos) ** 2, -1))
        if transport:
            spot = random_spots(k_spot, b, jnp.max(radius) + 0.12, params, size)
        else:
            # Only a respawning box reads a spot: skip the 16 candidates per box without respawn.
            spot = jax.lax.cond(
                jnp.asarray(params.respawn),
                lambda: random_spots(k_spot, b, jnp.max(radius) + 0.12, params, size),
                lambda: jnp.zeros((b, 2), jnp.float32),
            )
        moved = state.replace(
            time=state.time + 1,
            pos=pos,
            heading=heading,
            lin_vel=v,
            ang_vel=w,
            grip=grip,
            box_pos=box_pos,
            box_heading=bh,
            box_status=status,
        )
        if transport:
            moved = replace_transported(k_head, moved, deliver | dropped, spot, params, size)
        else:
            moved = release(moved, deliver, delivering, spot, params)
        # 6. Gripping (task forage): the nearest reachable emitting box within the grip cone.
        grips_new = jnp.zeros((), jnp.int32)
        if c.task == "forage":
            moved, grips_new = grip_boxes(moved, params)
        obs = self._observe(moved, params)
        light_now = obs[:, jnp.array([0, 7])]
        reward, found = step_reward(
            c.task, state, light_now, nest, (partner_now, pair_gap), waiting, delivering, params
        )
        home = all_home(state.box_status, moved.box_status)
        t_now = moved.time.astype(jnp.float32) * params.dt
        new_state = moved.replace(
            **record_deliveries(state, deliver, path, t_now),
            path=path,
            in_contact=in_contact,
            delivered=state.delivered + jnp.sum(deliver).astype(jnp.int32),
            grips=state.grips + grips_new,
            drops=state.drops + jnp.sum(dropped).astype(jnp.int32),
            collisions=state.collisions + jnp.sum(in_contact & ~state.in_contact).astype(jnp.int32),
            # Next step's references: a re-placed carrier starts from its new place.
            last_obs=obs,
            prev_light=light_now,
            prev_nest=obs[:, OBS["nest_distance"]] * size,
            found_steps=state.found_steps + jnp.sum(found & (moved.grip < 0)).astype(jnp.int32),
            done_time=jnp.where(home & (state.done_time < 0), t_now, state.done_time),
        )
        terminated = jnp.broadcast_to(home if c.task == "forage" else False, (n,))
        truncated = jnp.broadcast_to(new_state.time >= params.max_steps, (n,))
        info = {"metrics": self._metrics(new_state, params)}
        return noisy(k_noise, obs, params), new_state, reward, terminated, truncated, info

    def _metrics(self, state: BoxesState, params: BoxesParams) -> dict[str, Array]:
        """The episode so far (:func:`.metrics.metrics`)."""
        return episode_metrics(state, params)

    def global_state(self, state: BoxesState, params: BoxesParams | None = None) -> Array:
        """Agent-specific global state ``(N, 31 + 8)`` (:func:`.observation.global_state`)."""
        return critic_state(state, self._params(params), self.config.arena_size)

    def render_scene(self, state: BoxesState, params: BoxesParams | None = None) -> Any:
        from stigmax.core.scene import Scene

        params = self._params(params)
        s = jax.device_get(state)
        size = self.config.arena_size
        m = {k: float(v) for k, v in jax.device_get(self._metrics(state, params)).items()}
        status = np.asarray(s.box_status)
        big = np.asarray(s.box_big)
        r = np.where(big, float(params.big_box_radius), float(params.small_box_radius))
        shown = (status == FREE) | (status == HELD)
        circles = np.concatenate([np.asarray(s.box_pos), r[:, None]], 1)[shown]
        grip = np.asarray(s.grip)
        return Scene(
            width=size,
            height=size,
            agent_pos=np.asarray(s.pos),
            agent_heading=np.asarray(s.heading),
            agent_radius=float(params.robot_radius),
            agent_alive=np.ones(grip.shape, bool),
            agent_load=grip >= 0,
            circles=circles,
            nest=(float(params.nest_x), float(params.nest_y), float(params.nest_radius)),
            items=np.asarray(s.box_pos)[status == FREE],
            title=f"{self.env_id}  t={float(s.time) * float(params.dt):.1f} s",
            lines=[
                f"delivered {m['items_delivered']:.0f}  grips {m['grips']:.0f}",
                f"path {m['path_length']:.2f} m  drops {m['drops']:.0f}",
            ],
        )


def _make(**overrides: Any) -> BoxesEnv:
    return BoxesEnv(**overrides)


register("boxes-v0", _make, "Modular dynamic foraging: small, big and moving boxes (seeds/001).")

__all__ = [
    "DELIVERED",
    "FREE",
    "HELD",
    "LIGHT_ANGLES",
    "NUM_GLOBAL",
    "NUM_OBS",
    "OBS",
    "OBS_FEATURES",
    "TASKS",
    "UNUSED",
    "BoxesConfig",
    "BoxesEnv",
    "BoxesParams",
    "BoxesState",
]
