"""The multi-agent environment base class.

Every scenario and wrapper implements two pure functions, ``reset_env`` and ``step_env``; this base class
adds what all of them share, written and tested once:

* **auto-reset** from a freshly sampled state when an episode ends (:meth:`MultiAgentEnv.step`), and a
  batched variant (:meth:`MultiAgentEnv.step_batch`) that resets only the environments that ended,
  instead of all of them on every step as a ``vmap`` of ``step`` must;
* the **alive mask**: agents that are lost observe zeros, earn nothing and are reported as terminated;
* the split between ``terminated`` (task end or death) and ``truncated`` (time limit), per agent.

Conventions (agents always on the leading axis):

``obs``         ``(num_agents, *obs_shape)`` float32
``reward``      ``(num_agents,)`` float32
``terminated``  ``(num_agents,)`` bool — the agent's episode ended for a task reason or it was lost
``truncated``   ``(num_agents,)`` bool — the time limit cut the episode
``info``        dict of arrays; always holds ``episode_done`` (scalar bool), ``final_observation``
                (the observation *before* any auto-reset, for bootstrapping truncated episodes),
                ``final_global_state`` (the critic's :meth:`global_state` before any auto-reset) and
                ``metrics`` (the scenario's episode metrics up to and including this step: read them
                where ``episode_done`` is true to get finished episodes)

# Important: when ``info["episode_done"]`` is true, ``obs`` and ``state`` already belong to the next
# episode, while ``reward``, ``terminated``, ``truncated`` and ``info`` describe the step that ended the
# old one.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Any, Generic, TypeVar

import jax
import jax.numpy as jnp
from flax import struct

from stigmax.core import params as P
from stigmax.core.spaces import Space

Array = jax.Array


@struct.dataclass
class EnvState:
    """Fields every scenario state carries; scenarios subclass it."""

    time: Array  # () int32, steps since the episode began
    alive: Array  # (num_agents,) bool, False for lost or inactive agent slots


StateT = TypeVar("StateT")
ParamsT = TypeVar("ParamsT")
StepOut = tuple[Array, Any, Array, Array, Array, dict[str, Any]]


class MultiAgentEnv(abc.ABC, Generic[StateT, ParamsT]):
    """Pure, jittable multi-agent environment with fixed agent slots.

    Subclasses implement :meth:`reset_env`, :meth:`step_env`, :meth:`global_state` and the spaces.
    Scenarios configure themselves with :meth:`_configure`; wrappers delegate to the env they wrap.
    """

    env_id: str = "unregistered"
    nan_metrics: tuple[str, ...] = ()
    """Prefixes of metrics that are NaN until their event happens (e.g. the time of the k-th
    delivery); every other metric is always finite."""
    default_metric: str = "return"
    """The episode metric that reports, experiments and ``stigmax run`` lead with when none is
    named (``return`` is every env's; a scenario names its task metric, e.g. ``food_delivered``)."""
    obs_shape_chw: tuple[int, int, int] | None = None
    """``(C, H, W)`` when the observation is a grid flattened channel-major (``encoder='cnn'``
    reads it); ``None`` for a flat feature vector."""
    state_shape_chw: tuple[int, int, int] | None = None
    """``(C, H, W)`` of the global state when it is a grid (a centralized CNN critic reads it)."""
    graph_layout: tuple[int, int, int] | None = None
    """``(local_dim, msg_dim, num_agents)`` when the observation carries a graph block (the local
    features, the delivered message, then per robot the received mask, link quality and
    proximity; ``encoder='gcn'`` and export read it); ``None`` without one."""
    config: Any
    _default_params: Any

    # ---------------------------------------------------------------- configuration
    def _configure(self, config_cls: type, params_cls: type, overrides: dict[str, Any]) -> None:
        """Splits ``overrides`` between the static config and the traced params and validates both.

        Raises:
            ValueError: naming an unknown key (with the allowed ones) or an out-of-range value.
        """
        owner = self.env_id
        cfg_names = set(P.field_names(config_cls))
        par_names = set(P.field_names(params_cls))
        for key in overrides:
            if key not in cfg_names and key not in par_names:
                raise ValueError(P.unknown_key_message(owner, key, cfg_names | par_names))
        cfg_over = {k: v for k, v in overrides.items() if k in cfg_names}
        par_over = {k: v for k, v in overrides.items() if k in par_names}
        self.config = P.apply(config_cls(), cfg_over, owner)
        self._default_params = P.apply(params_cls(), par_over, owner)
        self.check_params(self._default_params)

    def check_params(self, params: ParamsT) -> None:
        """Cross-field checks between config and params; raises ``ValueError``. Default: none."""

    def replace_params(self, params: ParamsT | None = None, **changes: Any) -> ParamsT:
        """Returns validated params with ``changes`` applied (unknown keys and bad values raise)."""
        base = self.default_params if params is None else params
        out = P.apply(base, changes, self.env_id)
        self.check_params(out)
        return out

    @property
    def default_params(self) -> ParamsT:
        """The params this env was made with (defaults plus overrides given to ``make``)."""
        return self._default_params

    @property
    @abc.abstractmethod
    def num_agents(self) -> int:
        """Number of agent slots (the leading axis of every per-agent array)."""

    # ---------------------------------------------------------------- scenario interface
    @abc.abstractmethod
    def reset_env(self, key: Array, params: ParamsT) -> tuple[Array, StateT]:
        """Samples a fresh episode: ``(obs, state)``."""

    @abc.abstractmethod
    def step_env(self, key: Array, state: StateT, actions: Array, params: ParamsT) -> StepOut:
        """Advances one step without auto-reset."""

    @abc.abstractmethod
    def global_state(self, state: StateT, params: ParamsT | None = None) -> Array:
        """Agent-specific global state for centralized critics: ``(num_agents, state_dim)``."""

    @abc.abstractmethod
    def observation_space(self, params: ParamsT | None = None) -> Space:
        """The observation space of one agent."""

    @abc.abstractmethod
    def action_space(self, params: ParamsT | None = None) -> Space:
        """The action space of one agent."""

    def observation_prefixes(self) -> tuple[int, ...]:
        """Widths ``w`` for which ``obs[..., :w]`` is, feature for feature, the observation of
        another configuration of this env; the full width always is one.

        An env that can append optional features (``flocking-v0``'s ``extended_obs`` block for the
        classical models) lists the width without them, so a policy trained without the block acts
        in an env that has it on the prefix it was trained on
        (:func:`stigmax.policies.learned.observation_width_for`): one env, every policy.
        """
        return (int(self.observation_space().shape[-1]),)

    def alive_of(self, state: StateT) -> Array:
        """The ``(num_agents,)`` alive mask of a state (wrappers look inside theirs)."""
        return state.alive  # type: ignore[attr-defined]

    def render_scene(self, state: StateT, params: ParamsT | None = None) -> Any:
        """A numpy :class:`stigmax.core.scene.Scene` of one (unbatched) state, for frames and
        viewers."""
        raise NotImplementedError(f"{self.env_id} does not render")

    @property
    def unwrapped(self) -> MultiAgentEnv:
        """The innermost scenario: the env itself (a :class:`Wrapper` returns the one it wraps)."""
        return self

    # ---------------------------------------------------------------- public API
    def _params(self, params: ParamsT | None) -> ParamsT:
        return self.default_params if params is None else params

    def _masked_reset(self, key: Array, params: ParamsT) -> tuple[Array, StateT]:
        obs, state = self.reset_env(key, params)
        alive = self.alive_of(state)
        obs = jnp.where(alive.reshape(alive.shape + (1,) * (obs.ndim - 1)), obs, 0.0)
        return obs, state

    def _masked_step(self, key: Array, state: StateT, actions: Array, params: ParamsT) -> StepOut:
        was_alive = self.alive_of(state)
        obs, new_state, reward, terminated, truncated, info = self.step_env(
            key, state, actions, params
        )
        alive = self.alive_of(new_state)
        obs = jnp.where(alive.reshape(alive.shape + (1,) * (obs.ndim - 1)), obs, 0.0)
        reward = jnp.where(was_alive, reward, 0.0).astype(jnp.float32)
        terminated = terminated | ~alive
        done = jnp.all(terminated | truncated)
        # The critic's input before any auto-reset, to bootstrap time-limit truncations; XLA drops it
        # from programs that never read it (evaluation, plain rollouts).
        final_gs = self.global_state(new_state, params)
        info = {
            **info,
            "final_observation": obs,
            "final_global_state": final_gs,
            "episode_done": done,
        }
        return obs, new_state, reward, terminated, truncated, info

    def reset(self, key: Array, params: ParamsT | None = None) -> tuple[Array, StateT]:
        """Starts an episode. Pure: the same key gives the same episode."""
        return self._masked_reset(key, self._params(params))

    def step(
        self, key: Array, state: StateT, actions: Array, params: ParamsT | None = None
    ) -> StepOut:
        """Advances one step and auto-resets from a freshly sampled state when the episode ends."""
        params = self._params(params)
        key_step, key_reset = jax.random.split(key)
        obs, new_state, reward, terminated, truncated, info = self._masked_step(
            key_step, state, actions, params
        )
        obs, new_state = jax.lax.cond(
            info["episode_done"],
            lambda: self._masked_reset(key_reset, params),
            lambda: (obs, new_state),
        )
        return obs, new_state, reward, terminated, truncated, info

    def reset_batch(
        self, keys: Array, params: ParamsT | None = None, params_batched: bool = False
    ) -> tuple[Array, StateT]:
        """``vmap`` of :meth:`reset` over ``keys`` (and over ``params`` if ``params_batched``)."""
        axis = 0 if params_batched else None
        return jax.vmap(self._masked_reset, in_axes=(0, axis))(keys, self._params(params))

    def step_batch(
        self,
        keys: Array,
        states: StateT,
        actions: Array,
        params: ParamsT | None = None,
        params_batched: bool = False,
    ) -> StepOut:
        """Steps a batch of environments; identical to ``vmap(step)`` but resets only when needed.

        Under ``vmap``, the ``lax.cond`` in :meth:`step` becomes a select that samples a reset of every
        environment on every step. Here only the environments that ended are reset (see
        :func:`_reset_done`), and nothing is reset on the (usual) steps where none did.
        """
        params = self._params(params)
        axis = 0 if params_batched else None
        split = jax.vmap(jax.random.split)(keys)
        key_step, key_reset = split[:, 0], split[:, 1]
        obs, new_states, reward, terminated, truncated, info = jax.vmap(
            self._masked_step, in_axes=(0, 0, 0, axis)
        )(key_step, states, actions, params)
        obs, new_states = _reset_done(
            self._masked_reset,
            info["episode_done"],
            key_reset,
            params,
            params_batched,
            obs,
            new_states,
        )
        return obs, new_states, reward, terminated, truncated, info


def reset_group_size(num_envs: int) -> int:
    """How many environments :func:`_reset_done` resets at a time: an eighth of the batch (at least 1).

    Random-action episodes of some scenarios last ~25 steps, so a 1,024-env batch sees ~40 endings a
    step: one group of 128 covers them; a batch of 64 long episodes sees at most a few (group of 8).
    """
    return max(1, -(-num_envs // 8))


def _reset_done(
    reset: Callable[[Array, Any], tuple[Array, Any]],
    done: Array,
    keys: Array,
    params: Any,
    params_batched: bool,
    obs: Array,
    states: Any,
) -> tuple[Array, Any]:
    """Replaces the ended environments of a batch by fresh resets, computing resets only for those.

    Resetting the whole batch and selecting (what a ``vmap`` of :meth:`MultiAgentEnv.step` does)
    costs a full-batch reset whenever any environment ended. Here the ended environments' indices
    are taken in groups of :func:`reset_group_size`; each group is reset in one ``vmap`` and
    scattered back, in a loop that runs zero times when nothing ended. Environment ``i`` gets
    ``reset(keys[i], params[i])`` either way. A batch no larger than one group is reset whole under
    a ``cond`` instead: on XLA:CPU the loop made one 1,024-agent environment 5x slower.
    """
    num_envs = done.shape[0]
    group = reset_group_size(num_envs)
    count = jnp.sum(done.astype(jnp.int32))
    axis = 0 if params_batched else None

    if group >= num_envs:

        def reset_all() -> tuple[Array, Any]:
            obs_r, states_r = jax.vmap(reset, in_axes=(0, axis))(keys, params)

            def pick(x: Array, y: Array) -> Array:
                return jnp.where(done.reshape(done.shape + (1,) * (x.ndim - 1)), x, y)

            return pick(obs_r, obs), jax.tree_util.tree_map(pick, states_r, states)

        return jax.lax.cond(count > 0, reset_all, lambda: (obs, states))

    # Indices of ended envs first, in order; the padding ``num_envs`` is out of range: dropped below.
    order = jnp.nonzero(done, size=num_envs + group, fill_value=num_envs)[0]

    def body(carry: tuple[Array, Array, Any]) -> tuple[Array, Array, Any]:
        start, obs, states = carry
        idx = jax.lax.dynamic_slice(order, (start,), (group,))
        safe = jnp.minimum(idx, num_envs - 1)
        group_params = (
            jax.tree_util.tree_map(lambda x: x[safe], params) if params_batched else params
        )
        obs_r, states_r = jax.vmap(reset, in_axes=(0, axis))(keys[safe], group_params)

        def put(full: Array, part: Array) -> Array:
            return full.at[idx].set(part, mode="drop")

        return start + group, put(obs, obs_r), jax.tree_util.tree_map(put, states, states_r)

    _, obs, states = jax.lax.while_loop(
        lambda carry: carry[0] < count, body, (jnp.zeros((), jnp.int32), obs, states)
    )
    return obs, states


class Wrapper(MultiAgentEnv):
    """Base for wrappers: delegates everything to the wrapped env; override what changes."""

    def __init__(self, env: MultiAgentEnv):
        if not isinstance(env, MultiAgentEnv):
            raise TypeError(
                f"{type(self).__name__} wraps a MultiAgentEnv (e.g. stigmax.make('foraging-v0')), "
                f"got {type(env).__name__} {env!r}"
            )
        self.env = env
        self.env_id = env.env_id
        self.config = env.config
        self._default_params = env.default_params
        self.nan_metrics = env.nan_metrics
        self.default_metric = env.default_metric
        self.obs_shape_chw = env.obs_shape_chw
        self.state_shape_chw = env.state_shape_chw
        self.graph_layout = env.graph_layout

    @property
    def num_agents(self) -> int:
        return self.env.num_agents

    def check_params(self, params: Any) -> None:
        self.env.check_params(params)

    def reset_env(self, key: Array, params: Any) -> tuple[Array, Any]:
        return self.env.reset_env(key, params)

    def step_env(self, key: Array, state: Any, actions: Array, params: Any) -> StepOut:
        return self.env.step_env(key, state, actions, params)

    def global_state(self, state: Any, params: Any = None) -> Array:
        return self.env.global_state(state, params)

    def observation_space(self, params: Any = None) -> Space:
        return self.env.observation_space(params)

    def observation_prefixes(self) -> tuple[int, ...]:
        return self.env.observation_prefixes()

    def action_space(self, params: Any = None) -> Space:
        return self.env.action_space(params)

    def alive_of(self, state: Any) -> Array:
        return self.env.alive_of(state)

    def render_scene(self, state: Any, params: Any = None) -> Any:
        return self.env.render_scene(state, params)

    @property
    def unwrapped(self) -> MultiAgentEnv:
        """The innermost scenario."""
        env = self.env
        while isinstance(env, Wrapper):
            env = env.env
        return env


def next_global_state(
    done: Array, final_global_state: Array, recompute: Callable[[], Array]
) -> Array:
    """The global state ``(E, N, G)`` of the states an auto-resetting :meth:`~MultiAgentEnv.step_batch`
    returned, for trainers whose critic reads it.

    Where no episode ended (``done`` ``(E,)`` false) it is ``info["final_global_state"]``, which the
    step already computed; ``recompute()`` (the global state of the returned states) is evaluated
    only when some environment was reset, and used only for those.
    """
    return jax.lax.cond(
        jnp.any(done),
        lambda: jnp.where(done[:, None, None], recompute(), final_global_state),
        lambda: final_global_state,
    )
