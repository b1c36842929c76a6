"""Multi-agent DDPG with shared parameters, for continuous (Box) action spaces.

A deterministic tanh actor shared by all agents, one Q critic (local or global input), target actor
and critic with Polyak averaging (Lillicrap et al. 2016), Gaussian or Ornstein-Uhlenbeck exploration
noise on the ``[-1, 1]``-scaled action (the OU state per agent, restarted with episodes), on the
loop of :mod:`stigmax.algos.offpolicy`. Details: ``docs/training.md``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from stigmax.algos import curriculum as cur
from stigmax.algos.base import register_algorithm
from stigmax.algos.offpolicy import (
    FeedForwardActor,
    OffPolicyConfig,
    OffPolicyTrainer,
    ReplayBuffer,
    RunnerState,
    TwinQ,
    apply_grads,
    box_bounds,
    learned_policy,
    make_offpolicy_config,
    make_train_fn,
    mlp_torso,
    network_kwargs,
    polyak,
)
from stigmax.algos.ppo_core import masked_mean
from stigmax.core import params as P
from stigmax.core.env import MultiAgentEnv
from stigmax.nets.core import POLICY_GAIN, kernel_initializer
from stigmax.nets.description import ActorDescription, tanh_mlp_description

Array = jax.Array
PyTree = Any


# ------------------------------------------------------------------------------------------ config
@dataclasses.dataclass(frozen=True)
class DDPGConfig(OffPolicyConfig):
    """Hyper-parameters, validated by :func:`make_config`; the shared fields are
    :class:`stigmax.algos.offpolicy.OffPolicyConfig`'s.

    Defaults: actor and critic learning rates 1e-3 and hidden 256-256 (TD3's and CleanRL's DDPG),
    ``tau`` 0.005, ``gamma`` 0.99, Gaussian exploration noise of std 0.1 on the ``[-1, 1]``-scaled
    action (TD3 / CleanRL); the Ornstein-Uhlenbeck alternative with ``theta`` 0.15 and ``sigma`` 0.2
    (Lillicrap et al. 2016); ``learning_starts`` 5000 env steps of uniform random actions, batch 256,
    buffer 100,000 rows and one gradient step per 10 agent transitions as for SAC.
    """

    actor_lr: float = P.param(1e-3, lo=0.0, hi=1.0, doc="Actor Adam learning rate.")
    critic_lr: float = P.param(1e-3, lo=0.0, hi=1.0, doc="Critic Adam learning rate.")
    hidden: str = P.param(
        "256,256", doc="Hidden widths of actor and critic MLPs, comma-separated (or a list)."
    )
    noise: str = P.param(
        "gaussian",
        choices=("gaussian", "ou"),
        doc="Exploration noise: gaussian = independent N(0, noise_std^2) per step; ou = an "
        "Ornstein-Uhlenbeck process per agent (ou_theta, ou_sigma), reset at episode starts.",
    )
    noise_std: float = P.param(
        0.1, lo=0.0, hi=10.0, doc="Gaussian noise std, on the action scaled to [-1, 1]."
    )
    ou_theta: float = P.param(
        0.15, lo=0.0, hi=1.0, doc="OU mean reversion per step (lag-1 correlation 1 - theta)."
    )
    ou_sigma: float = P.param(
        0.2, lo=0.0, hi=10.0, doc="OU noise scale per step, on the action scaled to [-1, 1]."
    )

    @property
    def hidden_sizes(self) -> tuple[int, ...]:
        """``hidden`` as a tuple of widths."""
        return P.parse_widths(self.hidden, "ddpg")


def make_config(overrides: Mapping[str, Any] | None = None) -> DDPGConfig:
    """A validated :class:`DDPGConfig`; unknown keys and bad values raise naming the field."""
    return make_offpolicy_config(DDPGConfig(), overrides, "ddpg")


# ------------------------------------------------------------------------------------------ networks
@struct.dataclass
class Deterministic:
    """A deterministic policy's action behind the distribution interface the policies call:
    :meth:`mode` and :meth:`sample` both return it."""

    action: Array  # (..., A) in the Box

    def mode(self) -> Array:
        return self.action

    def sample(self, key: Array) -> Array:
        """The action itself: a deterministic actor has nothing to sample (exploration noise is
        the trainer's, :meth:`DDPG.explore`)."""
        return self.action


class DeterministicActor(FeedForwardActor):
    """MLP → linear head → ``tanh`` → rescaled onto the Box ``[low, high]``; one network for all
    agents.

    Call convention of :class:`stigmax.nets.Actor` (feed-forward, empty ``(B, 0)`` carry), so
    :class:`stigmax.policies.learned.LearnedPolicy` runs it: ``step(carry, obs, reset) -> (carry,
    Deterministic)``. :meth:`unit` is the ``tanh`` output in ``[-1, 1]``, :meth:`dist` the Box action.

    Attributes:
        action_dim: ``A``.
        low: the Box's lower bounds, one per dimension.
        high: its upper bounds.
        hidden: MLP widths.
        activation: MLP activation name.
        layer_norm: LayerNorm on the input and after each hidden layer.
        kernel_init: ``uniform`` or ``orthogonal``.
    """

    action_dim: int
    low: tuple[float, ...]
    high: tuple[float, ...]
    hidden: Sequence[int] = (256, 256)
    activation: str = "relu"
    layer_norm: bool = False
    kernel_init: str = "uniform"

    def setup(self) -> None:
        self.torso = mlp_torso(self.hidden, self.activation, self.layer_norm, self.kernel_init)
        self.head = nn.Dense(
            self.action_dim,
            kernel_init=kernel_initializer(self.kernel_init, POLICY_GAIN),
            bias_init=nn.initializers.zeros,
        )

    def unit(self, obs: Array) -> Array:
        """``obs (..., F) -> tanh(head(MLP(obs))) (..., A)`` in ``[-1, 1]``."""
        return jnp.tanh(self.head(self.torso(obs)))

    def dist(self, obs: Array) -> Deterministic:
        """``obs (..., F) -> Deterministic (..., A)``: ``center + half · unit(obs)``."""
        low = jnp.asarray(self.low, jnp.float32)
        high = jnp.asarray(self.high, jnp.float32)
        return Deterministic(0.5 * (high + low) + 0.5 * (high - low) * self.unit(obs))

    def describe(self, obs_dim: int, action_space: Any = None) -> ActorDescription:
        """This actor's :class:`~stigmax.nets.description.ActorDescription`: its MLP and the
        ``tanh`` head rescaled onto its own Box (``action_space`` is not needed).

        Raises:
            NotExportable: for an MLP without hidden layers.
        """
        del action_space
        return tanh_mlp_description(
            type(self).__name__,
            obs_dim,
            self.hidden,
            self.activation,
            self.layer_norm,
            self.low,
            self.high,
        )


def default_networks(env: MultiAgentEnv, config: DDPGConfig) -> tuple[nn.Module, nn.Module]:
    """The deterministic actor and the single Q critic for ``env``'s Box and ``config``'s sizes."""
    low, high = box_bounds(env, "DDPG")
    kwargs = network_kwargs(config)
    actor = DeterministicActor(action_dim=len(low), low=low, high=high, **kwargs)
    return actor, TwinQ(**kwargs, num_qs=1)


# ------------------------------------------------------------------------------------------ state
@struct.dataclass
class TrainState:
    """The whole training state: checkpointing it and restoring it resumes training exactly."""

    actor_params: PyTree
    target_actor_params: PyTree
    critic_params: PyTree
    target_critic_params: PyTree
    actor_opt: PyTree
    critic_opt: PyTree
    buffer: ReplayBuffer
    runner: RunnerState  # runner.noise (E·N, A): the OU process (None for Gaussian noise)
    curriculum: cur.CurriculumState
    key: Array  # (2,) uint32
    update: Array  # () int32 updates (steps of all envs) done
    env_steps: Array  # () int32 environment steps done (summed over environments)
    grad_steps: Array  # () int32 gradient steps done


LEARNER_FIELDS = (
    "actor_params",
    "target_actor_params",
    "critic_params",
    "target_critic_params",
    "actor_opt",
    "critic_opt",
    "grad_steps",
)
"""The :class:`TrainState` fields a gradient step reads and writes (:meth:`DDPG.learn_step`)."""

LEARN_METRICS = (
    "critic_loss",
    "actor_loss",
    "q_mean",
    "target_mean",
    "grad_norm_actor",
    "grad_norm_critic",
)


# ------------------------------------------------------------------------------------------ trainer
class DDPG(OffPolicyTrainer):
    """A multi-agent DDPG trainer for one env, config, curriculum and pair of networks.

    The loop (``init``, ``update``, ``run``/``train``, the attributes the training runner reads) is
    :class:`stigmax.algos.offpolicy.OffPolicyTrainer`'s; this class gives the learner and the
    exploration noise.

    Args:
        env: an env with a 1-D, bounded Box action space.
        config: hyper-parameters (default :class:`DDPGConfig`).
        curriculum: stages of env params within one phase (default: one stage).
        actor: actor module (default :func:`default_networks`): ``unit(obs)`` in ``[-1, 1]`` and
            ``dist(obs)`` with ``mode()``, as :class:`DeterministicActor`.
        critic: critic module, ``(inputs, action) -> (num_qs, ...)`` (the first Q is used).
    """

    NAME = "ddpg"
    LEARNER_FIELDS = LEARNER_FIELDS
    LEARN_METRICS = LEARN_METRICS
    state_cls = TrainState

    CARRIED_FIELDS = (*LEARNER_FIELDS, "buffer")
    """The :class:`TrainState` fields a curriculum phase switch keeps: the learner, its targets and
    the replay buffer."""

    def __init__(
        self,
        env: MultiAgentEnv,
        config: DDPGConfig | None = None,
        curriculum: cur.Curriculum | None = None,
        actor: nn.Module | None = None,
        critic: nn.Module | None = None,
    ):
        super().__init__(env, config or DDPGConfig(), curriculum, actor, critic)

    def default_networks(
        self, env: MultiAgentEnv, config: DDPGConfig
    ) -> tuple[nn.Module, nn.Module]:
        return default_networks(env, config)

    def init_learner(
        self, k_actor: Array, k_critic: Array, obs: Array, inputs: Array, action: Array
    ) -> dict[str, Any]:
        actor_params = self.actor.init(k_actor, obs, method="dist")
        critic_params = self.critic.init(k_critic, inputs, action)
        return dict(
            actor_params=actor_params,
            target_actor_params=jax.tree_util.tree_map(jnp.copy, actor_params),
            critic_params=critic_params,
            target_critic_params=jax.tree_util.tree_map(jnp.copy, critic_params),
            actor_opt=self.actor_tx.init(actor_params),
            critic_opt=self.critic_tx.init(critic_params),
        )

    # ---------------------------------------------------------------- exploration
    def initial_noise(self) -> Array | None:
        if self.config.noise != "ou":
            return None
        return jnp.zeros((self.batch, self.action_dim), jnp.float32)

    def explore(
        self, actor_params: PyTree, obs: Array, noise: Array | None, key: Array
    ) -> tuple[Array, Array | None]:
        """``μ(obs)`` plus the configured noise on the ``[-1, 1]`` scale, clipped into the Box; the
        next OU state (None for Gaussian noise)."""
        cfg = self.config
        unit = self.actor.apply(actor_params, obs, method="unit")
        xi = jax.random.normal(key, unit.shape, unit.dtype)
        if cfg.noise == "ou":
            noise = noise - cfg.ou_theta * noise + cfg.ou_sigma * xi
            eps = noise
        else:
            eps = cfg.noise_std * xi
        low, high = jnp.asarray(self.low), jnp.asarray(self.high)
        action = 0.5 * (high + low) + 0.5 * (high - low) * jnp.clip(unit + eps, -1.0, 1.0)
        return action, noise

    # ---------------------------------------------------------------- losses
    def critic_target(self, learner: Mapping[str, Any], batch: Mapping[str, Array]) -> Array:
        """``r + γ (1 − done) Q'(s', μ'(s'))`` from the target actor and target critic; no gradient."""
        next_action = self.actor.apply(
            learner["target_actor_params"], batch["next_obs"], method="dist"
        ).mode()
        next_in = self.critic_inputs(batch["next_obs"], batch.get("next_state"))
        q_next = self.critic.apply(learner["target_critic_params"], next_in, next_action)[0]
        target = batch["reward"] + self.config.gamma * (1.0 - batch["done"]) * q_next
        return jax.lax.stop_gradient(target)

    def actor_loss(
        self, actor_params: PyTree, critic_params: PyTree, batch: Mapping[str, Array]
    ) -> Array:
        """``−mean_mask Q(s, μ(s))``."""
        action = self.actor.apply(actor_params, batch["obs"], method="dist").mode()
        inputs = self.critic_inputs(batch["obs"], batch.get("state"))
        q = self.critic.apply(critic_params, inputs, action)[0]
        return -masked_mean(q, batch["mask"])

    def learn_step(
        self, learner: Mapping[str, Any], batch: Mapping[str, Array], key: Array
    ) -> tuple[dict[str, Any], dict[str, Array]]:
        """One gradient step of critic and actor on ``batch``, then Polyak on both targets.

        Args:
            learner: the :data:`LEARNER_FIELDS` of a :class:`TrainState`, as a dict.
            batch: replay rows, leaves ``(batch_size, ...)``.
            key: unused (DDPG's step is deterministic given the batch); kept for the shared loop.

        Returns:
            The updated learner dict and the step's :data:`LEARN_METRICS`.
        """
        del key
        learner = dict(learner)
        target = self.critic_target(learner, batch)
        c_loss, q_mean, g_critic = self.critic_step(learner, batch, target)
        a_loss, g_actor = jax.value_and_grad(self.actor_loss)(
            learner["actor_params"], learner["critic_params"], batch
        )
        learner["actor_params"], learner["actor_opt"] = apply_grads(
            self.actor_tx, g_actor, learner["actor_opt"], learner["actor_params"]
        )
        grad_steps = learner["grad_steps"] + 1
        learner["grad_steps"] = grad_steps
        tau = self.target_tau(grad_steps)
        for name in ("actor", "critic"):
            learner[f"target_{name}_params"] = polyak(
                learner[f"{name}_params"], learner[f"target_{name}_params"], tau
            )
        info = {
            "critic_loss": c_loss,
            "actor_loss": a_loss,
            "q_mean": q_mean,
            "target_mean": masked_mean(target, batch["mask"]),
            "grad_norm_actor": optax.tree.norm(g_actor),
            "grad_norm_critic": optax.tree.norm(g_critic),
        }
        return learner, info


def ddpg_policy(
    env: MultiAgentEnv,
    actor_params: PyTree,
    config: DDPGConfig | Mapping[str, Any] | None = None,
    actor: nn.Module | None = None,
) -> Any:
    """A trained DDPG actor as a :class:`stigmax.core.policy.Policy`, without a trainer: acts with
    ``μ(s)`` (no exploration noise). The actor is rebuilt by :func:`default_networks` from the config
    the parameters were trained with (or given)."""
    return learned_policy(
        env, actor_params, config, DDPGConfig, make_config, default_networks, True, actor
    )


def make_train(
    config: DDPGConfig | Mapping[str, Any] | None = None,
    env: MultiAgentEnv | None = None,
    curriculum: cur.Curriculum | None = None,
    actor: nn.Module | None = None,
    critic: nn.Module | None = None,
) -> Callable[[Array], tuple[TrainState, dict[str, Array]]]:
    """``train(key) -> (final TrainState, per-update metrics)``: pure and jittable (the trainer is
    ``train.trainer``).

    Args:
        config: a :class:`DDPGConfig` or its overrides.
        env: the environment (required: DDPG needs a continuous action space).
        curriculum: stages of env params (default: one stage, the env's params).
        actor: actor network (default: :func:`default_networks`).
        critic: critic network.
    """
    return make_train_fn(DDPG, DDPGConfig, make_config, config, env, curriculum, actor, critic)


register_algorithm("ddpg", DDPG, make_config, "multi-agent DDPG, shared parameters, Box actions")
