"""The networks MAPPO builds for an env (MLP, CNN or graph encoder; categorical or Gaussian head)
and the minibatch split that keeps whole swarms together for a graph encoder."""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from stigmax.algos.mappo_config import MAPPOConfig
from stigmax.core import params as P
from stigmax.core.env import MultiAgentEnv
from stigmax.core.spaces import Box, Discrete, MultiDiscrete
from stigmax.nets import (
    ENCODERS,
    Actor,
    Critic,
)

Array = jax.Array
PyTree = Any


def action_nvec(env: MultiAgentEnv) -> tuple[int, ...]:
    """The choices per sub-action of a (Multi)Discrete action space.

    Raises:
        ValueError: for any other space (a Box is handled by :func:`action_dim`).
    """
    space = env.action_space()
    if isinstance(space, MultiDiscrete):
        return tuple(int(n) for n in np.asarray(space.nvec).reshape(-1))
    if isinstance(space, Discrete):
        return (int(space.n),)
    raise ValueError(
        f"MAPPO needs a Discrete or MultiDiscrete action space; {env.env_id} has {space!r}"
    )


def action_dim(env: MultiAgentEnv) -> int | None:
    """``prod(shape)`` of a Box action space (the Gaussian head's dimensions); None otherwise."""
    space = env.action_space()
    if isinstance(space, Box):
        return int(np.prod(space.shape, dtype=np.int64))
    return None


def _check_action_space(env: MultiAgentEnv) -> None:
    space = env.action_space()
    if not isinstance(space, Box | Discrete | MultiDiscrete):
        raise ValueError(
            f"MAPPO needs a Discrete, MultiDiscrete or Box action space; {env.env_id} has {space!r}"
        )


def default_networks(env: MultiAgentEnv, config: MAPPOConfig) -> tuple[nn.Module, nn.Module]:
    """The reference networks: MLP → GRU → head for actor and critic (feed-forward if configured).

    With ``encoder='cnn'`` the MLP becomes a :class:`stigmax.nets.ConvEncoder`: the actor's over
    ``env.obs_shape_chw``, the critic's over ``env.state_shape_chw`` (centralized) or
    ``env.obs_shape_chw`` (local, IPPO). With ``encoder='gcn'`` the actor is a
    :class:`stigmax.nets.GraphEncoder` over ``env.graph_layout``; so is the critic when
    ``critic='local'`` (it reads the observations), while a centralized critic keeps the MLP on the
    global state, which has no graph layout.

    The actor's head follows the env's action space: categorical for (Multi)Discrete, a diagonal
    Gaussian (initial log-std ``config.log_std_init``) for Box.
    """
    _check_action_space(env)
    kwargs: dict[str, Any] = dict(
        hidden=config.hidden,
        mlp_layers=config.mlp_layers,
        activation=config.activation,
        recurrent=config.recurrent,
        layer_norm=config.layer_norm,
    )
    actor_kwargs, critic_kwargs = dict(kwargs), dict(kwargs)
    if config.encoder == "cnn":
        channels = P.parse_widths(config.cnn_channels, "mappo", field="cnn_channels")
        # A centralized critic reads the global state, whose grid has more channels than the obs.
        critic_field = "obs_shape_chw" if config.critic == "local" else "state_shape_chw"
        for target, field in ((actor_kwargs, "obs_shape_chw"), (critic_kwargs, critic_field)):
            target.update(encoder="cnn", obs_shape=_grid_shape(env, field), cnn_channels=channels)
    elif config.encoder == "gcn":
        layout = _graph_layout(env)
        targets = (actor_kwargs, critic_kwargs) if config.critic == "local" else (actor_kwargs,)
        for target in targets:
            target.update(encoder="gcn", graph_layout=layout)
    elif config.encoder != "mlp":
        raise ValueError(f"mappo: 'encoder' = {config.encoder!r}; allowed: {', '.join(ENCODERS)}")
    dim = action_dim(env)
    if dim is not None:
        actor = Actor(continuous_dim=dim, log_std_init=config.log_std_init, **actor_kwargs)
    else:
        actor = Actor(num_actions=action_nvec(env), **actor_kwargs)
    return actor, Critic(**critic_kwargs)


def _grid_shape(env: MultiAgentEnv, field: str) -> tuple[int, int, int]:
    """``env.<field>`` as ``(C, H, W)``, what ``encoder='cnn'`` reshapes the flat input to.

    Raises:
        ValueError: naming the field and the env when the env has no such grid layout.
    """
    shape = env.obs_shape_chw if field == "obs_shape_chw" else env.state_shape_chw
    if shape is None or len(tuple(shape)) != 3:
        raise ValueError(
            f"mappo: encoder 'cnn' needs env.{field} = (C, H, W), the grid layout of its flat "
            f"inputs; {env.env_id} has {field} = {shape!r} "
            f"(use encoder 'mlp' for this env)"
        )
    return tuple(int(s) for s in shape)  # type: ignore[return-value]


def _graph_layout(env: MultiAgentEnv) -> tuple[int, int, int]:
    """``env.graph_layout`` as ``(local_dim, msg_dim, num_agents)``, what ``encoder='gcn'`` reads.

    Raises:
        ValueError: naming the env when it has no such layout, or one that does not match its
            observation width or agent count.
    """
    name = env.env_id
    layout = env.graph_layout
    if layout is None or len(tuple(layout)) != 3:
        raise ValueError(
            f"mappo: encoder 'gcn' needs env.graph_layout = (local_dim, msg_dim, num_agents), the "
            f"communication-graph layout of its observation rows; {name} has graph_layout = "
            f"{layout!r} (use encoder 'mlp' for this env)"
        )
    local_dim, msg_dim, n = (int(s) for s in layout)
    width = int(env.observation_space().shape[-1])
    if n != env.num_agents or width != local_dim + msg_dim + 3 * n:
        raise ValueError(
            f"mappo: {name}.graph_layout = {tuple(layout)!r} does not match its {env.num_agents} "
            f"agents and {width}-feature observations (local_dim + msg_dim + 3 * num_agents)"
        )
    return local_dim, msg_dim, n


def swarm_minibatch_indices(
    key: Array, num_columns: int, group: int, num_minibatches: int
) -> Array:
    """A random split of ``num_columns`` training-chunk columns into ``num_minibatches`` minibatches
    ``(num_minibatches, num_columns // num_minibatches)`` that keeps blocks of ``group`` consecutive
    columns whole and in order.

    :func:`ppo_core.chunk_sequences` puts chunk ``c`` of sequence ``b`` at column ``c * B + b``
    (``B = num_envs * num_agents``, env-major), so with ``group = num_agents`` each block is one
    (chunk, env): a whole swarm, as a graph encoder needs. ``group = 1`` is the plain permutation
    (the same indices as ``jax.random.permutation(key, num_columns)``).

    Raises:
        ValueError: if ``group`` does not divide ``num_columns`` or ``num_minibatches`` does not
            divide the number of groups.
    """
    if num_columns % group:
        raise ValueError(f"{num_columns} columns do not split into groups of {group}")
    groups = num_columns // group
    if groups % num_minibatches:
        raise ValueError(
            f"{groups} swarm groups (of {group} columns) do not split into {num_minibatches} "
            f"minibatches"
        )
    perm = jax.random.permutation(key, groups)
    idx = (perm[:, None] * group + jnp.arange(group)[None, :]).reshape(-1)
    return idx.reshape((num_minibatches, num_columns // num_minibatches))


def _is_graph(module: nn.Module) -> bool:
    return getattr(module, "encoder", "mlp") == "gcn"
