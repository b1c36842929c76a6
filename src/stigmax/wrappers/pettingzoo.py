"""PettingZoo ``ParallelEnv`` adapter: one unbatched stigmax environment behind dicts of numpy arrays.

The adapter is for interoperability (PettingZoo tooling, libraries that speak its API, API and seed
tests), not for speed: it runs one environment, crosses the host/device boundary every step and builds
Python dicts. Train with the batched JAX API (:meth:`MultiAgentEnv.step_batch`) instead.

Semantics that differ from the JAX API:

* no auto-reset: the adapter calls the env's masked ``reset_env``/``step_env`` directly, and an empty
  :attr:`PettingZooParallelEnv.agents` list means the episode is over until :meth:`reset`;
* agents are named ``agent_0 … agent_{N-1}`` after their slots; ``agents`` holds those that are alive
  and not yet terminated or truncated, and every ``step`` returns dicts over the agents that were live
  when it began, so an agent's last ``step`` output is the one where it finished;
* randomness is a JAX key chain started from ``reset(seed=...)``; a ``reset()`` without a seed continues
  from the last seed (or from fresh OS entropy if never seeded), as Gymnasium does.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from pettingzoo.utils.env import ParallelEnv

from stigmax.core.env import MultiAgentEnv
from stigmax.core.spaces import Box, Discrete, MultiDiscrete, Space

AgentID = str

RENDER_MODES = ("rgb_array",)

# (observations, rewards, terminations, truncations, infos), each keyed by agent name.
StepResult = tuple[
    dict[AgentID, np.ndarray],
    dict[AgentID, float],
    dict[AgentID, bool],
    dict[AgentID, bool],
    dict[AgentID, dict[str, Any]],
]


class _ByIdentity:
    """Hashes an env by identity, so it can be a static ``jit`` argument whatever its ``__eq__``."""

    __slots__ = ("env",)

    def __init__(self, env: MultiAgentEnv) -> None:
        self.env = env

    def __hash__(self) -> int:
        return id(self.env)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _ByIdentity) and other.env is self.env


# Module-level jitted functions with the env as a static argument: every adapter over the same env
# object shares one compiled reset and one compiled step (``parallel_seed_test`` builds two adapters),
# while adapters over different envs compile their own.
@functools.partial(jax.jit, static_argnums=0)
def _reset(env: _ByIdentity, key: jax.Array, params: Any) -> tuple[jax.Array, Any, jax.Array]:
    obs, state = env.env._masked_reset(key, params)
    return obs, state, env.env.alive_of(state)


@functools.partial(jax.jit, static_argnums=0)
def _step(env: _ByIdentity, key: jax.Array, state: Any, actions: jax.Array, params: Any) -> Any:
    obs, new_state, reward, terminated, truncated, info = env.env._masked_step(
        key, state, actions, params
    )
    return obs, new_state, reward, terminated, truncated, info, env.env.alive_of(new_state)


def _default_action(space: Space) -> np.ndarray | None:
    """The all-zero action if it lies in ``space`` (the fill for missing actions), else ``None``."""
    zero = np.zeros(space.shape, np.dtype(space.dtype))
    if isinstance(space, (Discrete, MultiDiscrete)):
        return zero
    if isinstance(space, Box):
        low, high = space._bounds()
        return zero if bool(np.all((low <= 0) & (high >= 0))) else None
    return None


def _filler_action(space: Space) -> np.ndarray:
    """Some valid action for slots whose action is ignored (dead or finished agents)."""
    if isinstance(space, Box):
        low, high = space._bounds()
        return np.clip(np.zeros(space.shape, np.float32), low, high).astype(np.dtype(space.dtype))
    return np.zeros(space.shape, np.dtype(space.dtype))


def _to_numpy(tree: Any) -> Any:
    return jax.tree_util.tree_map(np.asarray, tree)


class PettingZooParallelEnv(ParallelEnv):
    """A stigmax :class:`~stigmax.core.env.MultiAgentEnv` as a PettingZoo ``ParallelEnv``.

    Args:
        env: the scenario (or wrapped scenario) to expose, or a registered env id
            (``PettingZooParallelEnv("foraging-v0", num_agents=8)``).
        params: env params to run with; ``None`` uses ``env.default_params``.
        render_mode: ``"rgb_array"`` to let :meth:`render` return frames, or ``None``.
        **env_overrides: with an env id, the overrides ``stigmax.make`` gets.

    Raises:
        ValueError: for an unsupported ``render_mode``, an unknown env id or override.
        TypeError: for an ``env`` that is neither a stigmax env nor an env id.
    """

    def __init__(
        self,
        env: MultiAgentEnv | str,
        params: Any = None,
        render_mode: str | None = None,
        **env_overrides: Any,
    ) -> None:
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(
                f"unsupported render_mode {render_mode!r}; allowed: None, {', '.join(RENDER_MODES)}"
            )
        if isinstance(env, str):
            from stigmax.core.registry import make

            env = make(env, **env_overrides)  # an unknown id or override raises, naming it
        elif env_overrides:
            raise ValueError(
                f"PettingZooParallelEnv: overrides {sorted(env_overrides)} are for an env id; "
                "pass them to stigmax.make, or give the env id instead of an env"
            )
        if not isinstance(env, MultiAgentEnv):
            raise TypeError(
                "PettingZooParallelEnv: 'env' must be a stigmax MultiAgentEnv or a registered env "
                f"id such as 'foraging-v0', got {type(env).__name__} {env!r}"
            )
        self.env = env
        self.params = env.default_params if params is None else params
        self.render_mode = render_mode
        self.metadata = {"render_modes": list(RENDER_MODES), "name": env.env_id}
        self.possible_agents: list[AgentID] = [f"agent_{i}" for i in range(env.num_agents)]
        self.agents: list[AgentID] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self._static = _ByIdentity(env)

        self._obs_space = env.observation_space(self.params)
        self._act_space = env.action_space(self.params)
        # One Gymnasium space object per agent, built once: PettingZoo requires the same object on every
        # call, and separate objects let each agent's sampler be seeded on its own.
        self.observation_spaces = {a: self._obs_space.to_gymnasium() for a in self.possible_agents}
        self.action_spaces = {a: self._act_space.to_gymnasium() for a in self.possible_agents}
        self._default = _default_action(self._act_space)
        self._filler = _filler_action(self._act_space)

        self._state: Any = None
        self._key: jax.Array | None = None
        self._seed_rng: np.random.Generator | None = None
        self._done = np.zeros(env.num_agents, bool)
        self._state_space: gymnasium.spaces.Box | None = None

    # ---------------------------------------------------------------- spaces
    def _check_agent(self, agent: AgentID) -> None:
        if agent not in self._index:
            raise KeyError(
                f"unknown agent {agent!r}; agents are agent_0 … agent_{self.max_num_agents - 1}"
            )

    def observation_space(self, agent: AgentID) -> gymnasium.spaces.Space:
        """The Gymnasium observation space of ``agent`` (the same object on every call)."""
        self._check_agent(agent)
        return self.observation_spaces[agent]

    def action_space(self, agent: AgentID) -> gymnasium.spaces.Space:
        """The Gymnasium action space of ``agent`` (the same object on every call)."""
        self._check_agent(agent)
        return self.action_spaces[agent]

    # ---------------------------------------------------------------- episode
    def _next_seed(self, seed: int | None) -> int:
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
                raise ValueError(f"seed must be a non-negative integer or None, got {seed!r}")
            self._seed_rng = np.random.default_rng(int(seed))
            return int(seed)
        if self._seed_rng is None:
            self._seed_rng = np.random.default_rng()
        return int(self._seed_rng.integers(0, 2**31 - 1))

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[AgentID, np.ndarray], dict[AgentID, dict[str, Any]]]:
        """Starts an episode.

        Args:
            seed: a non-negative integer makes the episode reproducible (it also seeds every agent's
                action and observation space, so their ``sample()`` is reproducible too); ``None``
                continues from the previous seed's random stream.
            options: accepted for API compatibility and ignored.

        Returns:
            ``(observations, infos)`` over the agents alive at the start.
        """
        del options
        jax_seed = self._next_seed(seed)
        if seed is not None:
            for i, agent in enumerate(self.possible_agents):
                self.action_spaces[agent].seed(jax_seed + i)
                self.observation_spaces[agent].seed(jax_seed + i)
        self._key, key_reset = jax.random.split(jax.random.key(jax_seed))
        obs, self._state, alive = _reset(self._static, key_reset, self.params)
        obs, alive = np.array(obs), np.asarray(alive, bool)
        self._done = np.zeros(self.max_num_agents, bool)
        self.agents = [a for a, i in self._index.items() if alive[i]]
        return {a: obs[self._index[a]] for a in self.agents}, {a: {} for a in self.agents}

    def _action_array(self, actions: dict[AgentID, Any]) -> np.ndarray:
        """Stacks the dict into the ``(num_agents, *shape)`` array the env steps with."""
        for agent in actions:
            self._check_agent(agent)
        missing = [a for a in self.agents if a not in actions]
        if missing and self._default is None:
            raise ValueError(
                f"no action for live agents {missing}: the action space {self._act_space} has no zero "
                "action to stand in, so every agent in env.agents needs one"
            )
        shape, dtype = tuple(self._act_space.shape), np.dtype(self._act_space.dtype)
        out = np.broadcast_to(self._filler, (self.max_num_agents, *shape)).copy()
        for agent in self.agents:
            i = self._index[agent]
            if agent not in actions:
                out[i] = self._default
                continue
            a = np.asarray(actions[agent])
            if a.shape != shape:
                raise ValueError(f"action for {agent} has shape {a.shape}, expected {shape}")
            cast = a.astype(dtype)
            if np.issubdtype(dtype, np.integer) and not np.array_equal(cast, a):
                raise ValueError(f"action {actions[agent]!r} for {agent} is not an integer choice")
            a = cast
            if not self.action_spaces[agent].contains(a if shape else a.item()):
                raise ValueError(
                    f"action {actions[agent]!r} for {agent} is outside {self._act_space}"
                )
            out[i] = a
        return out

    def step(self, actions: dict[AgentID, Any]) -> StepResult:
        """Advances every live agent one step.

        Args:
            actions: one action per agent in :attr:`agents`. Live agents without an action take the zero
                action if it is in the action space (else ``ValueError``); actions for agents that are
                not live are ignored.

        Returns:
            ``(observations, rewards, terminations, truncations, infos)`` over the agents that were live
            when the step began. On the step that ends the episode, each info holds ``"metrics"``: the
            scenario's episode metrics as numpy.

        Raises:
            RuntimeError: before :meth:`reset` or after the episode ended.
            KeyError: for an unknown agent name. ``ValueError``: for a malformed or out-of-space action.
        """
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if not self.agents:
            raise RuntimeError("the episode is over (no live agents): call reset()")
        act = self._action_array(actions)
        self._key, key_step = jax.random.split(self._key)
        obs, self._state, reward, terminated, truncated, info, alive = _step(
            self._static, key_step, self._state, jnp.asarray(act), self.params
        )
        obs, reward = np.array(obs), np.asarray(reward)
        terminated, truncated = np.asarray(terminated, bool), np.asarray(truncated, bool)
        alive = np.asarray(alive, bool)
        live = self.agents
        idx = np.array([self._index[a] for a in live])
        self._done[idx] |= terminated[idx] | truncated[idx] | ~alive[idx]
        episode_done = bool(info["episode_done"])
        if episode_done:
            self._done[:] = True
        # Slots inactive when the step began may become alive (spawning); finished agents never return.
        self.agents = [a for a, i in self._index.items() if alive[i] and not self._done[i]]

        infos: dict[AgentID, dict[str, Any]] = {a: {} for a in live}
        if episode_done and "metrics" in info:
            metrics = _to_numpy(info["metrics"])
            for a in live:
                infos[a]["metrics"] = metrics
        return (
            {a: obs[self._index[a]] for a in live},
            {a: float(reward[self._index[a]]) for a in live},
            {a: bool(terminated[self._index[a]] or not alive[self._index[a]]) for a in live},
            {a: bool(truncated[self._index[a]]) for a in live},
            infos,
        )

    # ---------------------------------------------------------------- extras
    def render(self) -> np.ndarray | None:
        """The current frame as ``(H, W, 3)`` uint8 when ``render_mode == "rgb_array"``, else ``None``."""
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' to the adapter"
            )
            return None
        if self._state is None:
            raise RuntimeError("call reset() before render()")
        from stigmax.render.frames import render_frame

        return render_frame(self.env.render_scene(self._state, self.params))

    def state(self) -> np.ndarray:
        """The env's global state, ``(num_agents, state_dim)`` float32: one row per agent slot."""
        if self._state is None:
            raise RuntimeError("call reset() before state()")
        return np.asarray(self.env.global_state(self._state, self.params), np.float32)

    @property
    def state_space(self) -> gymnasium.spaces.Box:
        """An unbounded Box of :meth:`state`'s shape (the scenario declares no bounds for it)."""
        if self._state_space is None:

            def shape_of() -> Any:
                _, st = self.env.reset_env(jax.random.key(0), self.params)
                return self.env.global_state(st, self.params)

            shape = jax.eval_shape(shape_of).shape
            self._state_space = gymnasium.spaces.Box(-np.inf, np.inf, shape, np.float32)
        return self._state_space

    def close(self) -> None:
        """Nothing to release: the adapter holds no window or process."""
