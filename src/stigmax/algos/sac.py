"""Multi-agent Soft Actor-Critic with shared parameters, for continuous (Box) action spaces.

A tanh-squashed Gaussian actor shared by all agents, twin Q critics on the local observation or the
global state (``critic_input``), Polyak targets and automatic temperature (Haarnoja et al. 2018), on
the collection/replay loop of :mod:`stigmax.algos.offpolicy`. The losses, layout and costs are in
``docs/training.md``.

# Important: what goes into the buffer.
# * ``next_obs`` is ``info["final_observation"]`` (before the auto-reset); ``next_state`` likewise.
# * ``done`` is the agent's ``terminated`` only: a time-limit truncation bootstraps.
# * ``mask`` is whether the agent was alive *before* the step; losses are means over masked rows.
"""

from __future__ import annotations

import dataclasses
import math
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
    QNetwork,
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

_LOG_2PI = math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)


# ------------------------------------------------------------------------------------------ config
@dataclasses.dataclass(frozen=True)
class SACConfig(OffPolicyConfig):
    """Hyper-parameters, validated by :func:`make_config`; the shared fields are
    :class:`stigmax.algos.offpolicy.OffPolicyConfig`'s, whose defaults are SAC's.

    Where the defaults come from. The document (``shared/seeds/003_...``: appendix A, table A1; section
    5.10, fig. 5.11, the ML-Agents SAC trainer file; section 5.8.2) gives: ``batch_size`` 256,
    ``buffer_size`` 100,000, the learning rate 3e-4 (one rate for every network: ``actor_lr`` and
    ``critic_lr``), ``tau`` 0.005, ``gamma`` 0.99, ``agent_steps_per_update`` 10 (ML-Agents'
    ``steps_per_update``), ``init_alpha`` 0.01 (ML-Agents' ``init_entcoef``; the bullet list of
    section 5.10 says 0.2, the trainer file and table A1 say 0.01) with automatic tuning
    (``autotune_alpha``), ReLU activations and hidden sizes 256-128-64 (section 5.8.2's drone network; its
    trainer file and table A1 say 2 × 128). The document's ``normalize: true`` (running observation
    normalisation) is not reproduced; ``layer_norm`` gives an input LayerNorm instead.

    Ours (common SAC practice, not in the document): ``alpha_lr`` (= the document's single learning
    rate), ``target_entropy_scale`` −1 (target −action_dim, Haarnoja et al. 2018), ``log_std_min`` /
    ``log_std_max`` −5 / 2 (soft clip, as in CleanRL), ``learning_starts`` 5000 (CleanRL's; ML-Agents'
    ``buffer_init_steps`` is 0), ``target_update_every`` 1, no gradient clipping, Adam eps 1e-8,
    ``num_envs``, ``total_env_steps``, ``critic_input``, ``layer_norm`` and ``kernel_init``.
    """

    alpha_lr: float = P.param(3e-4, lo=0.0, hi=1.0, doc="Temperature (log alpha) learning rate.")
    init_alpha: float = P.param(1e-2, lo=1e-8, hi=1e4, doc="Initial (or fixed) temperature.")
    autotune_alpha: bool = P.param(
        True, doc="Learn log alpha to match the target entropy; False keeps alpha = init_alpha."
    )
    target_entropy_scale: float = P.param(
        -1.0, lo=-100.0, hi=100.0, doc="Target entropy per action dimension (target = this x dim)."
    )
    log_std_min: float = P.param(-5.0, lo=-20.0, hi=10.0, doc="Lower bound of the log-std.")
    log_std_max: float = P.param(2.0, lo=-20.0, hi=10.0, doc="Upper bound of the log-std.")

    @property
    def hidden_sizes(self) -> tuple[int, ...]:
        """``hidden`` as a tuple of widths."""
        return P.parse_widths(self.hidden, "sac")


def make_config(overrides: Mapping[str, Any] | None = None) -> SACConfig:
    """A validated :class:`SACConfig`; unknown keys and bad values raise naming the field."""
    cfg = make_offpolicy_config(SACConfig(), overrides, "sac")
    if cfg.log_std_min >= cfg.log_std_max:
        raise ValueError(
            f"sac: 'log_std_min' = {cfg.log_std_min} must be below 'log_std_max' = "
            f"{cfg.log_std_max}"
        )
    return cfg


# ------------------------------------------------------------------------------------------ networks
def log1m_tanh_sq(z: Array) -> Array:
    """``log(1 − tanh(z)²)`` without cancellation: ``2 (log 2 − z − softplus(−2z))``.

    The direct form is ``log(0) = −inf`` as soon as ``tanh`` rounds to ±1 (|z| ≳ 9 in float32), which
    would make the log-probability of a saturated action infinite; this one stays exact for any z.
    """
    return 2.0 * (_LOG_2 - z - jax.nn.softplus(-2.0 * z))


@struct.dataclass
class TanhNormal:
    """A diagonal Gaussian squashed by ``tanh`` and rescaled affinely onto a Box ``[low, high]``.

    ``action = center + half · tanh(z)``, ``z ~ N(mean, exp(log_std)²)``, with ``center = (high +
    low)/2`` and ``half = (high − low)/2``. Log-probabilities are densities on the Box: the Gaussian's
    minus the log-Jacobians of ``tanh`` and of the rescaling, summed over action dimensions. Sampling is
    reparameterised, so gradients flow from the action and its log-probability into ``mean`` and
    ``log_std``.
    """

    mean: Array  # (..., A) pre-squash mean
    log_std: Array  # (..., A) pre-squash log-std, already clipped
    low: Array  # (A,)
    high: Array  # (A,)

    @property
    def _center(self) -> Array:
        return 0.5 * (self.high + self.low)

    @property
    def _half(self) -> Array:
        return 0.5 * (self.high - self.low)

    def _log_prob_pre(self, z: Array, eps: Array) -> Array:
        """Log-density of the Box action made from ``z = mean + std · eps``."""
        log_normal = -0.5 * jnp.square(eps) - self.log_std - 0.5 * _LOG_2PI
        return jnp.sum(log_normal - log1m_tanh_sq(z) - jnp.log(self._half), axis=-1)

    def sample_and_log_prob(self, key: Array) -> tuple[Array, Array]:
        """A reparameterised sample ``(..., A)`` in the Box and its log-density ``(...)``."""
        eps = jax.random.normal(key, self.mean.shape, self.mean.dtype)
        z = self.mean + jnp.exp(self.log_std) * eps
        return self._center + self._half * jnp.tanh(z), self._log_prob_pre(z, eps)

    def sample(self, key: Array) -> Array:
        """A sample ``(..., A)`` in the Box."""
        return self.sample_and_log_prob(key)[0]

    def log_prob(self, action: Array) -> Array:
        """Log-density ``(...)`` of Box actions ``(..., A)`` (inverted through ``atanh``).

        Training never calls this (it uses :meth:`sample_and_log_prob`, exact for any ``z``); actions on
        the boundary are pulled 1e-6 inside, where ``atanh`` is finite.
        """
        u = jnp.clip((action - self._center) / self._half, -1.0 + 1e-6, 1.0 - 1e-6)
        z = jnp.arctanh(u)
        eps = (z - self.mean) * jnp.exp(-self.log_std)
        return self._log_prob_pre(z, eps)

    def mode(self) -> Array:
        """The deterministic action ``center + half · tanh(mean)`` (greedy evaluation)."""
        return self._center + self._half * jnp.tanh(self.mean)


class SquashedGaussianActor(FeedForwardActor):
    """MLP → mean and log-std heads → :class:`TanhNormal` on the Box; one network for all agents.

    The log-std is soft-clipped, ``log_std_min + ½ (max − min)(tanh(raw) + 1)``, so it stays in range
    without the zero gradient of a hard clip. Kernels follow ``kernel_init`` (:func:`stigmax.nets.core.kernel_initializer`),
    biases start at zero; with ``orthogonal`` both heads get the small policy gain of
    :mod:`stigmax.nets.core`.

    Call convention of :class:`stigmax.nets.Actor` (feed-forward, empty ``(B, 0)`` carry), so the
    trainers' policy wrappers run it: ``step(carry, obs (B, F), reset (B,)) -> (carry, dist)``.
    :meth:`dist` is the plain form the trainer uses.

    Attributes:
        action_dim: ``A``.
        low: the Box's lower bounds, one per dimension.
        high: its upper bounds.
        hidden: MLP widths.
        activation: MLP activation name.
        layer_norm: LayerNorm on the input and after each hidden layer.
        log_std_min: lower log-std bound.
        log_std_max: upper log-std bound.
        kernel_init: ``uniform`` or ``orthogonal``.
    """

    action_dim: int
    low: tuple[float, ...]
    high: tuple[float, ...]
    hidden: Sequence[int] = (256, 128, 64)
    activation: str = "relu"
    layer_norm: bool = False
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    kernel_init: str = "uniform"

    def setup(self) -> None:
        self.torso = mlp_torso(self.hidden, self.activation, self.layer_norm, self.kernel_init)
        head = dict(
            kernel_init=kernel_initializer(self.kernel_init, POLICY_GAIN),
            bias_init=nn.initializers.zeros,
        )
        self.mean_head = nn.Dense(self.action_dim, **head)
        self.log_std_head = nn.Dense(self.action_dim, **head)

    def dist(self, obs: Array) -> TanhNormal:
        """``obs (..., F) -> TanhNormal (..., A)``."""
        h = self.torso(obs)
        raw = self.log_std_head(h)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (
            jnp.tanh(raw) + 1.0
        )
        return TanhNormal(
            mean=self.mean_head(h),
            log_std=log_std,
            low=jnp.asarray(self.low, jnp.float32),
            high=jnp.asarray(self.high, jnp.float32),
        )

    def describe(self, obs_dim: int, action_space: Any = None) -> ActorDescription:
        """This actor's :class:`~stigmax.nets.description.ActorDescription`: its MLP and the
        ``tanh`` of its mean head rescaled onto its own Box (the log-std head is not described;
        ``action_space`` is not needed).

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


def default_networks(env: MultiAgentEnv, config: SACConfig) -> tuple[nn.Module, nn.Module]:
    """The actor and twin critic for ``env``'s Box and ``config``'s sizes."""
    low, high = box_bounds(env)
    kwargs = network_kwargs(config)
    actor = SquashedGaussianActor(
        action_dim=len(low),
        low=low,
        high=high,
        log_std_min=config.log_std_min,
        log_std_max=config.log_std_max,
        **kwargs,
    )
    return actor, TwinQ(**kwargs)


def temperature_loss(
    log_alpha: Array, log_prob: Array, mask: Array, target_entropy: float | Array
) -> Array:
    """``−log α · mean(log π + H_target)`` over masked rows; its gradient moves ``log α`` up while the
    policy's entropy ``−mean(log π)`` is below the target and down while it is above."""
    return -log_alpha * masked_mean(jax.lax.stop_gradient(log_prob) + target_entropy, mask)


# ------------------------------------------------------------------------------------------ state
@struct.dataclass
class TrainState:
    """The whole training state: checkpointing it and restoring it resumes training exactly."""

    actor_params: PyTree
    critic_params: PyTree
    target_critic_params: PyTree
    log_alpha: Array  # () float32
    actor_opt: PyTree
    critic_opt: PyTree
    alpha_opt: PyTree
    buffer: ReplayBuffer
    runner: RunnerState
    curriculum: cur.CurriculumState
    key: Array  # (2,) uint32
    update: Array  # () int32 updates (steps of all envs) done
    env_steps: Array  # () int32 environment steps done (summed over environments)
    grad_steps: Array  # () int32 gradient steps done


LEARNER_FIELDS = (
    "actor_params",
    "critic_params",
    "target_critic_params",
    "log_alpha",
    "actor_opt",
    "critic_opt",
    "alpha_opt",
    "grad_steps",
)
"""The :class:`TrainState` fields a gradient step reads and writes (:meth:`SAC.learn_step`)."""

LEARN_METRICS = (
    "critic_loss",
    "actor_loss",
    "alpha_loss",
    "alpha",
    "entropy",
    "q_mean",
    "target_mean",
    "grad_norm_actor",
    "grad_norm_critic",
)


# ------------------------------------------------------------------------------------------ trainer
class SAC(OffPolicyTrainer):
    """A multi-agent SAC trainer for one env, config, curriculum and pair of networks.

    ``init(key)`` builds a :class:`TrainState`; ``update(state)`` steps every env once, stores the
    transitions and runs the gradient steps; ``run(state, n)`` runs ``n`` updates in one ``lax.scan``
    (``train`` is the same); :func:`make_train` wraps them into one pure ``train(key)``. All jittable.
    The loop is :class:`stigmax.algos.offpolicy.OffPolicyTrainer`'s; the attributes the training
    runner reads (``steps_per_update``, ``num_updates``, ``num_agents``, ``tables``, ``stage_params``,
    ``actor``, ``metric_names``) mean what they mean on :class:`stigmax.algos.mappo.MAPPO`.

    Args:
        env: an env with a 1-D, bounded Box action space.
        config: hyper-parameters (default :class:`SACConfig`).
        curriculum: stages of env params within one phase (default: one stage).
        actor: actor module (default :func:`default_networks`); the
            :class:`SquashedGaussianActor` interface (``dist(obs)`` returning a :class:`TanhNormal`-like
            distribution with ``sample_and_log_prob``).
        critic: critic module, ``(inputs, action) -> (num_qs, ...)``.
    """

    NAME = "sac"
    LEARNER_FIELDS = LEARNER_FIELDS
    LEARN_METRICS = LEARN_METRICS
    state_cls = TrainState

    CARRIED_FIELDS = (*LEARNER_FIELDS, "buffer")
    """The :class:`TrainState` fields a curriculum phase switch keeps (``stigmax.training.transfer``):
    the learner and its replay buffer (off-policy rows stay valid across env changes)."""

    def __init__(
        self,
        env: MultiAgentEnv,
        config: SACConfig | None = None,
        curriculum: cur.Curriculum | None = None,
        actor: nn.Module | None = None,
        critic: nn.Module | None = None,
    ):
        config = config or SACConfig()
        super().__init__(env, config, curriculum, actor, critic)
        self.target_entropy = float(config.target_entropy_scale * self.action_dim)
        self.alpha_tx = optax.adam(config.alpha_lr, eps=config.adam_eps)

    def default_networks(
        self, env: MultiAgentEnv, config: SACConfig
    ) -> tuple[nn.Module, nn.Module]:
        return default_networks(env, config)

    def init_learner(
        self, k_actor: Array, k_critic: Array, obs: Array, inputs: Array, action: Array
    ) -> dict[str, Any]:
        actor_params = self.actor.init(k_actor, obs, method="dist")
        critic_params = self.critic.init(k_critic, inputs, action)
        log_alpha = jnp.asarray(math.log(self.config.init_alpha), jnp.float32)
        return dict(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=jax.tree_util.tree_map(jnp.copy, critic_params),
            log_alpha=log_alpha,
            actor_opt=self.actor_tx.init(actor_params),
            critic_opt=self.critic_tx.init(critic_params),
            alpha_opt=self.alpha_tx.init(log_alpha),
        )

    def explore(
        self, actor_params: PyTree, obs: Array, noise: Array | None, key: Array
    ) -> tuple[Array, None]:
        """A sample of the policy (SAC explores by its own entropy)."""
        return self.actor.apply(actor_params, obs, method="dist").sample(key), None

    def idle_metrics(self, learner: Mapping[str, Any]) -> dict[str, Array]:
        return {**super().idle_metrics(learner), "alpha": jnp.exp(learner["log_alpha"])}

    # ---------------------------------------------------------------- losses
    def critic_target(
        self, learner: Mapping[str, Any], batch: Mapping[str, Array], key: Array
    ) -> Array:
        """The clipped double-Q soft target ``r + γ (1 − done) (min_j Q'_j(s', a') − α log π(a'|s'))``
        with ``a' ~ π(·|s')`` from the current actor and the target critics; no gradient."""
        cfg = self.config
        alpha = jnp.exp(learner["log_alpha"])
        dist = self.actor.apply(learner["actor_params"], batch["next_obs"], method="dist")
        next_action, next_logp = dist.sample_and_log_prob(key)
        next_in = self.critic_inputs(batch["next_obs"], batch.get("next_state"))
        q_next = self.critic.apply(learner["target_critic_params"], next_in, next_action)
        soft_v = jnp.min(q_next, axis=0) - alpha * next_logp
        target = batch["reward"] + cfg.gamma * (1.0 - batch["done"]) * soft_v
        return jax.lax.stop_gradient(target)

    def actor_loss(
        self,
        actor_params: PyTree,
        critic_params: PyTree,
        log_alpha: Array,
        batch: Mapping[str, Array],
        key: Array,
    ) -> tuple[Array, Array]:
        """``mean_mask (α log π(ã|s) − min_j Q_j(s, ã))`` with ``ã`` reparameterised; and ``log π``."""
        alpha = jax.lax.stop_gradient(jnp.exp(log_alpha))
        dist = self.actor.apply(actor_params, batch["obs"], method="dist")
        action, logp = dist.sample_and_log_prob(key)
        inputs = self.critic_inputs(batch["obs"], batch.get("state"))
        q = jnp.min(self.critic.apply(critic_params, inputs, action), axis=0)
        return masked_mean(alpha * logp - q, batch["mask"]), logp

    def learn_step(
        self, learner: Mapping[str, Any], batch: Mapping[str, Array], key: Array
    ) -> tuple[dict[str, Any], dict[str, Array]]:
        """One gradient step of critics, actor and temperature on ``batch``, then Polyak.

        Args:
            learner: the :data:`LEARNER_FIELDS` of a :class:`TrainState`, as a dict.
            batch: replay rows (``obs``, ``action``, ``reward``, ``next_obs``, ``done``, ``mask``, and
                ``state``/``next_state`` for a global critic), leaves ``(batch_size, ...)``.
            key: randomness of the two action samples.

        Returns:
            The updated learner dict and the step's :data:`LEARN_METRICS`.
        """
        cfg = self.config
        k_target, k_actor = jax.random.split(key)
        learner = dict(learner)
        mask = batch["mask"]

        target = self.critic_target(learner, batch, k_target)
        c_loss, q_mean, g_critic = self.critic_step(learner, batch, target)

        (a_loss, logp), g_actor = jax.value_and_grad(self.actor_loss, has_aux=True)(
            learner["actor_params"], learner["critic_params"], learner["log_alpha"], batch, k_actor
        )
        learner["actor_params"], learner["actor_opt"] = apply_grads(
            self.actor_tx, g_actor, learner["actor_opt"], learner["actor_params"]
        )

        t_loss, g_alpha = jax.value_and_grad(temperature_loss)(
            learner["log_alpha"], logp, mask, self.target_entropy
        )
        if cfg.autotune_alpha:
            learner["log_alpha"], learner["alpha_opt"] = apply_grads(
                self.alpha_tx, g_alpha, learner["alpha_opt"], learner["log_alpha"]
            )

        grad_steps = learner["grad_steps"] + 1
        learner["grad_steps"] = grad_steps
        learner["target_critic_params"] = polyak(
            learner["critic_params"], learner["target_critic_params"], self.target_tau(grad_steps)
        )
        info = {
            "critic_loss": c_loss,
            "actor_loss": a_loss,
            "alpha_loss": t_loss,
            "alpha": jnp.exp(learner["log_alpha"]),
            "entropy": -masked_mean(logp, mask),
            "q_mean": q_mean,
            "target_mean": masked_mean(target, mask),
            "grad_norm_actor": optax.tree.norm(g_actor),
            "grad_norm_critic": optax.tree.norm(g_critic),
        }
        return learner, info


def sac_policy(
    env: MultiAgentEnv,
    actor_params: PyTree,
    config: SACConfig | Mapping[str, Any] | None = None,
    deterministic: bool = True,
    actor: nn.Module | None = None,
) -> Any:
    """A trained SAC actor as a :class:`stigmax.core.policy.Policy`, without a trainer.

    For evaluation code that has only the parameters (e.g. from a checkpoint's ``actor_params``) and
    the config they were trained with: the actor is rebuilt by :func:`default_networks` (or given).
    ``deterministic`` acts with ``tanh(mean)`` rescaled to the Box; otherwise actions are sampled.
    """
    return learned_policy(
        env, actor_params, config, SACConfig, make_config, default_networks, deterministic, actor
    )


def make_train(
    config: SACConfig | Mapping[str, Any] | None = None,
    env: MultiAgentEnv | None = None,
    curriculum: cur.Curriculum | None = None,
    actor: nn.Module | None = None,
    critic: nn.Module | None = None,
) -> Callable[[Array], tuple[TrainState, dict[str, Array]]]:
    """``train(key) -> (final TrainState, per-update metrics)``: pure and jittable.

    Args:
        config: a :class:`SACConfig` or its overrides.
        env: the environment (required: SAC needs a continuous action space).
        curriculum: stages of env params (default: one stage, the env's params).
        actor: actor network (default: :func:`default_networks`).
        critic: critic network.
    """
    return make_train_fn(SAC, SACConfig, make_config, config, env, curriculum, actor, critic)


register_algorithm(
    "sac", SAC, make_config, "multi-agent Soft Actor-Critic, shared parameters, Box actions"
)

__all__ = [
    "LEARNER_FIELDS",
    "LEARN_METRICS",
    "SAC",
    "QNetwork",
    "ReplayBuffer",
    "RunnerState",
    "SACConfig",
    "SquashedGaussianActor",
    "TanhNormal",
    "TrainState",
    "TwinQ",
    "box_bounds",
    "default_networks",
    "log1m_tanh_sq",
    "make_config",
    "make_train",
    "polyak",
    "sac_policy",
    "temperature_loss",
]
