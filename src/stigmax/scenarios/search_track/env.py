"""``search-track-v0``: find and track moving targets, relay what is seen to a base (seeds/002).

The env class and its registration; the pieces live beside it (:mod:`.types`, :mod:`.knowledge`,
:mod:`.spf`, :mod:`.dynamics`, :mod:`.reward`, :mod:`.observation`, :mod:`.metrics`). The design,
its sources and measurements: ``docs/scenarios/search_track.md``.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stigmax.core import comms
from stigmax.core.env import MultiAgentEnv, StepOut
from stigmax.core.registry import register
from stigmax.core.spaces import Box, Discrete
from stigmax.scenarios.search_track.dynamics import (
    losses,
    move_drones,
    move_targets,
    sample_cells,
    spawn,
)
from stigmax.scenarios.search_track.knowledge import (
    cell_grid,
    discs,
    forwarded,
    knowledge_step,
    message_size_bytes,
    one_hot_cells,
    pack_stamp,
    pair_within,
    stamp_hops,
    stamp_time,
)
from stigmax.scenarios.search_track.metrics import accumulate
from stigmax.scenarios.search_track.metrics import metrics as episode_metrics
from stigmax.scenarios.search_track.observation import global_state as critic_state
from stigmax.scenarios.search_track.observation import observe
from stigmax.scenarios.search_track.reward import eq1_reward, spf_shaping, total_reward
from stigmax.scenarios.search_track.spf import drone_field, spf_field, spf_kernels
from stigmax.scenarios.search_track.types import (
    ALLIES,
    CHANNELS,
    HOP_BASE,
    HOP_CAP,
    MOVES,
    NEVER,
    NUM_SHARED,
    REWARD_TERMS,
    SEARCHED_ALLIES,
    SEARCHED_TARGETS,
    SELF_BASE,
    SPF,
    SPF_MODES,
    STATE_EXTRA,
    TARGETS,
    SearchTrackConfig,
    SearchTrackParams,
    SearchTrackState,
    episode_counters,
)

Array = jax.Array


class SearchTrackEnv(MultiAgentEnv[SearchTrackState, SearchTrackParams]):
    """Drones search a grid for moving targets and relay what they see to a base (seeds/002).

    ``N = num_agents`` drones and a fixed base at cell ``(g // 2, g // 2)`` of a
    ``g × g`` grid (``g = grid_size``) each keep decaying maps that they merge, by element-wise
    maximum, with every node in ``comm_radius`` once per step; ``T = num_targets`` targets
    random-walk. Units are cells and steps. ``spf_mode`` (static) puts a stigmergic potential
    field Φ in the observation and the reward ("obs_reward"), the observation only ("obs") or
    nowhere ("none"). World, sensing, links, kernels and defaults: ``docs/scenarios/search_track.md``.

    - observation: ``(N, C·g·g)`` float32 in [−1, 1], per drone the channels ``(C, g, g)``
      flattened channel-major (``obs.reshape(N, *env.obs_shape_chw)``, maps indexed ``[y, x]``):
        - 0 searched_targets, 1 targets, 2 searched_allies, 3 allies: decaying maps in [0, 1],
          a mark ``exp(−age / map_decay_tau)`` old (:data:`CHANNELS`)
        - 4 self_base: 1 at the drone's own cell and at the base
        - 5 spf: Φ in (−1, 1); absent with ``spf_mode = "none"`` (C = 5, else 6)
    - action: ``(N,)`` int, ``Discrete(5)``: 0 stay, 1 east (+x), 2 west (−x), 3 north (+y),
      4 south (−y); ``Discrete(9)`` with ``diagonal_moves`` adds 5 NE, 6 NW, 7 SE, 8 SW. Moves
      off the grid stop at the edge.
    - reward: ``(N,)`` float32, ``base_reward_weight · R(base) + drone_reward_weight · R(drone)
      + spf_reward_weight · (Φ(p_old) − Φ(p_new))`` (the last in "obs_reward" only), with eq. 1
      ``R = (1/T) Σ_k exp(−(t − t_k) / reward_tau)`` over the node's last known detection time
      ``t_k`` of each target (0 if never); ``info["reward_terms"]``: the unweighted ``base``,
      ``drone`` and ``spf`` terms, ``(N,)`` each.
    - global state: ``(N, (C + 7)·g·g)`` float32 (:attr:`state_shape_chw`): own observation, the
      base's maps 0–3, the alive drones' cells, the targets' cells and ``t / max_steps``.
    - episode: ``terminated`` only for lost drones (``agent_loss``), ``truncated`` at ``max_steps``.
    - state: :class:`SearchTrackState`
        - pos ``(N, 2)`` int32 drone cells ``(x, y)``, heading ``(N,)`` float32
        - targets ``(T, 2)`` int32 target cells
        - maps ``(N + 1, 4, g, g)`` float32: channels 0–3 of every node, the base last
        - stamps ``(N + 1, T)`` int32: freshest detection per node and target, packed
          ``time · 256 + 255 − hops`` (:func:`pack_stamp`; :data:`NEVER` if none)
        - spf ``(N, g, g)`` float32: Φ after the last step
        - line_maps, line_stamps: :class:`~stigmax.core.comms.DelayLine` of ``max_latency + 1``
          slots for the in-flight messages
        - visited ``(g, g)`` bool; alive, active, fail_time ``(N,)``; episode tallies

    ```python
    import jax
    import stigmax

    env = stigmax.make("search-track-v0", grid_size=16, num_agents=2)
    key = jax.random.key(0)
    obs, state = jax.jit(env.reset)(key)
    actions = env.action_space().sample(key, env.num_agents)
    obs, state, reward, terminated, truncated, info = jax.jit(env.step)(key, state, actions)
    assert obs.shape == (2, 6 * 16 * 16) and reward.shape == (2,)
    print(info["metrics"]["base_reward"])
    ```
    """

    default_metric = "base_reward"

    env_id = "search-track-v0"

    def __init__(self, **overrides: Any):
        self._configure(SearchTrackConfig, SearchTrackParams, overrides)
        c = self.config
        g = c.grid_size
        self.use_spf = c.spf_mode != "none"
        self.num_channels = 6 if self.use_spf else 5
        self.channels = CHANNELS[: self.num_channels]
        self.obs_shape_chw = (self.num_channels, g, g)
        self.obs_dim = self.num_channels * g * g
        self.state_shape_chw = (self.num_channels + len(STATE_EXTRA), g, g)
        self.state_dim = int(np.prod(self.state_shape_chw))
        self.base = np.array([g // 2, g // 2], np.int32)
        self.num_moves = 9 if c.diagonal_moves else 5
        self.message_size_bytes = message_size_bytes(g, c.num_targets)

    @property
    def num_agents(self) -> int:
        return self.config.num_agents

    def check_params(self, params: SearchTrackParams) -> None:
        c = self.config

        def fail(msg: str) -> None:
            raise ValueError(f"{self.env_id}: {msg}")

        def known(v: Any) -> bool:
            return isinstance(v, (int, float))

        if known(params.num_active_agents) and params.num_active_agents > c.num_agents:
            fail(
                f"'num_active_agents' = {params.num_active_agents} is out of range; allowed: "
                f"0 <= num_active_agents <= num_agents ({c.num_agents})"
            )
        if known(params.latency) and params.latency > c.max_latency:
            fail(
                f"'latency' = {params.latency} exceeds 'max_latency' = {c.max_latency} "
                "(the delay buffer's size); raise max_latency"
            )
        if known(params.target_min_distance):
            g = c.grid_size
            far = math.hypot(g // 2, g // 2)  # the corner (0, 0) is the farthest cell
            if params.target_min_distance > far:
                fail(
                    f"'target_min_distance' = {params.target_min_distance} leaves no cell for "
                    f"targets; the farthest cell is {far:.2f} from the base"
                )
        if c.spf_mode != "none":
            for name in ("spf_target_radius", "spf_overlap_radius", "comm_radius"):
                value = getattr(params, name)
                if known(value) and value > c.spf_kernel_radius:
                    fail(
                        f"'{name}' = {value} exceeds 'spf_kernel_radius' = {c.spf_kernel_radius}: "
                        "the SPF kernel would be cut off; raise spf_kernel_radius"
                    )

    def observation_space(self, params: SearchTrackParams | None = None) -> Box:
        """Maps in [0, 1], Φ in (−1, 1): flattened ``(C, H, W)``, see :attr:`obs_shape_chw`."""
        return Box(low=-1.0, high=1.0, shape=(self.obs_dim,))

    def observation_prefixes(self) -> tuple[int, ...]:
        """With the SPF, its first 5·H·W features are the ``spf_mode = "none"`` observation."""
        g = self.config.grid_size
        return (self.obs_dim, 5 * g * g) if self.use_spf else (self.obs_dim,)

    def action_space(self, params: SearchTrackParams | None = None) -> Discrete:
        return Discrete(self.num_moves)

    def _knowledge_step(
        self,
        key: Array,
        state: SearchTrackState,
        pos: Array,
        alive: Array,
        targets: Array,
        time: Array,
        params: SearchTrackParams,
    ) -> tuple[dict[str, Any], dict[str, Array]]:
        """Decay, sensing and one communication round (:func:`.knowledge.knowledge_step`)."""
        return knowledge_step(
            key,
            state,
            pos,
            alive,
            targets,
            time,
            params,
            base=self.base,
            max_latency=self.config.max_latency,
        )

    def _spf(self, maps: Array, params: SearchTrackParams) -> Array:
        """Φ ``(N, H, W)`` of the drones' maps (zeros with ``spf_mode = "none"``)."""
        return drone_field(maps, params, self.config.spf_kernel_radius, self.use_spf)

    def _observe(self, state: SearchTrackState) -> Array:
        """``(N, C, H, W)`` observation channels (unflattened, unmasked)."""
        return observe(state, self.base, self.use_spf)

    def reset_env(self, key: Array, params: SearchTrackParams) -> tuple[Array, SearchTrackState]:
        c = self.config
        n, g, t = c.num_agents, c.grid_size, c.num_targets
        k_pos, k_tgt, k_loss, k_fail, k_comm = jax.random.split(key, 5)
        pos, targets = spawn(k_pos, k_tgt, params, self.base, n, t, g)
        active, fail_time = losses(k_loss, k_fail, params, n)
        state = SearchTrackState(
            time=jnp.zeros((), jnp.int32),
            alive=active,
            pos=pos,
            heading=jnp.zeros((n,), jnp.float32),
            active=active,
            fail_time=fail_time,
            targets=targets,
            maps=jnp.zeros((n + 1, NUM_SHARED, g, g), jnp.float32),
            stamps=jnp.full((n + 1, t), NEVER, jnp.int32),
            spf=jnp.zeros((n, g, g), jnp.float32),
            line_maps=comms.delay_init(n + 1, (NUM_SHARED, g, g), c.max_latency),
            line_stamps=comms.delay_init(n + 1, (t,), c.max_latency, jnp.int32),
            visited=jnp.zeros((g, g), bool),
            **episode_counters(n),
        )
        knowledge, stats = self._knowledge_step(
            k_comm, state, pos, active, targets, state.time, params
        )
        state = state.replace(**knowledge, **stats)
        state = state.replace(spf=self._spf(state.maps, params))
        return self._observe(state).reshape(n, -1), state

    def step_env(
        self, key: Array, state: SearchTrackState, actions: Array, params: SearchTrackParams
    ) -> StepOut:
        c = self.config
        n, g = c.num_agents, c.grid_size
        k_move, k_dir, k_comm = jax.random.split(key, 3)
        alive = state.alive
        pos, heading = move_drones(state.pos, state.heading, actions, alive, self.num_moves, g)
        targets = move_targets(k_move, k_dir, state.targets, params.target_move_prob, g)
        time = state.time + 1
        now_alive = alive & (time < state.fail_time)
        knowledge, stats = self._knowledge_step(
            k_comm, state, pos, now_alive, targets, time, params
        )
        spf = self._spf(knowledge["maps"], params)

        # Eq. 1 at the base and on each drone's own knowledge, plus shaping along the field the
        # drone observed when it chose its move.
        r_base = eq1_reward(knowledge["stamps"][n], time, params.reward_tau)
        r_drone = eq1_reward(knowledge["stamps"][:n], time, params.reward_tau)
        shaped = c.spf_mode == "obs_reward"
        if shaped:
            shaping = spf_shaping(state.spf, state.pos, pos, alive)
        else:
            shaping = jnp.zeros((n,), jnp.float32)
        reward, terms = total_reward(r_base, r_drone, shaping, alive, params, shaped)

        tallies = accumulate(state, reward, r_base, r_drone, shaping, alive, stats)
        new_state = state.replace(
            time=time,
            alive=now_alive,
            pos=pos,
            heading=heading,
            targets=targets,
            spf=spf,
            **knowledge,
            **tallies,
        )
        obs = self._observe(new_state).reshape(n, -1)
        terminated = ~now_alive
        truncated = jnp.full((n,), time >= params.max_steps)
        info = {"metrics": self._metrics(new_state), "reward_terms": terms}
        return obs, new_state, reward, terminated, truncated, info

    def _metrics(self, state: SearchTrackState) -> dict[str, Array]:
        """The episode so far (:func:`.metrics.metrics`)."""
        return episode_metrics(state)

    def global_state(
        self, state: SearchTrackState, params: SearchTrackParams | None = None
    ) -> Array:
        """Per drone, flattened :attr:`state_shape_chw`; dead drones' rows are zero."""
        params = self._params(params)
        return critic_state(state, self.base, self.use_spf, params.max_steps)

    def render_scene(self, state: SearchTrackState, params: SearchTrackParams | None = None) -> Any:
        """Drones (orange while sensing a target), targets, the base, radio links, base maps."""
        from stigmax.core.scene import Scene

        s = jax.device_get(state)
        p = self._params(params)
        g = self.config.grid_size
        metrics = {k: float(v) for k, v in jax.device_get(self._metrics(state)).items()}
        pos = np.asarray(s.pos, np.float64) + 0.5
        targets = np.asarray(s.targets, np.float64) + 0.5
        alive = np.asarray(s.alive)
        d2 = ((pos[:, None] - targets[None]) ** 2).sum(-1)
        sensing = np.any(d2 <= float(p.target_sensor_radius) ** 2, axis=1) & alive
        base_maps = np.asarray(s.maps)[-1]
        # The env's own link rule (core.comms.comm_graph), on cell centres.
        nodes = np.concatenate([pos, np.asarray(self.base, np.float64)[None] + 0.5])
        up = np.concatenate([alive, [True]])
        adj = comms.comm_graph(jnp.asarray(nodes, jnp.float32), jnp.asarray(up), p.comm_radius)
        i, j = np.nonzero(np.triu(np.asarray(adj), k=1))
        links = np.concatenate([nodes[i], nodes[j]], axis=1)  # (L, 4)
        return Scene(
            width=float(g),
            height=float(g),
            agent_pos=pos,
            agent_heading=np.asarray(s.heading),
            agent_radius=0.4,
            agent_alive=alive,
            agent_load=sensing,
            field=base_maps[[SEARCHED_TARGETS, TARGETS]],
            links=links,
            nest=(float(self.base[0]) + 0.5, float(self.base[1]) + 0.5, 0.6),
            items=targets,
            title=f"{self.env_id}  t={int(s.time)}",
            lines=[
                f"base reward {metrics['base_reward']:.2f}  relays {metrics['relay_chains']:.0f}",
                f"coverage {metrics['coverage']:.2f}  alive {metrics['alive_agents']:.0f}",
            ],
        )


def _make(**overrides: Any) -> SearchTrackEnv:
    return SearchTrackEnv(**overrides)


register(
    "search-track-v0",
    _make,
    "Search and track moving targets with merged decaying maps and an SPF (seeds/002).",
)

# Everything this module defined before the split stays importable from it (and the package).
__all__ = [
    "ALLIES",
    "CHANNELS",
    "HOP_BASE",
    "HOP_CAP",
    "MOVES",
    "NEVER",
    "NUM_SHARED",
    "REWARD_TERMS",
    "SEARCHED_ALLIES",
    "SEARCHED_TARGETS",
    "SELF_BASE",
    "SPF",
    "SPF_MODES",
    "STATE_EXTRA",
    "TARGETS",
    "SearchTrackConfig",
    "SearchTrackEnv",
    "SearchTrackParams",
    "SearchTrackState",
    "cell_grid",
    "discs",
    "episode_counters",
    "eq1_reward",
    "forwarded",
    "one_hot_cells",
    "pack_stamp",
    "pair_within",
    "sample_cells",
    "spf_field",
    "spf_kernels",
    "stamp_hops",
    "stamp_time",
]
