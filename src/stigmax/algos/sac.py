"""Multi-agent Soft Actor-Critic with shared parameters, for continuous (Box) action spaces.

One tanh-squashed Gaussian actor, shared by all agents, acts on each agent's own observation
(decentralised execution); twin Q-functions read the agent's observation and action, or, with
``critic_input="global"``, the env's agent-specific global state, the agent's own observation and its
action (a centralised critic, used in training only). Every (environment, agent) pair is one stream of
transitions into one replay buffer, so a swarm of ``N`` agents in ``E`` environments adds ``E·N`` rows per
step and one set of parameters learns from all of them (parameter sharing, as in the document's
ML-Agents setup where every drone of a behaviour trains one policy).

The algorithm is SAC with clipped double-Q targets, Polyak-averaged target critics and automatic
temperature tuning (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and Applications"):

* critic:  ``y = r + γ (1 − terminated) (min_j Q'_j(s', a') − α log π(a'|s'))``, ``a' ~ π(·|s')``;
  loss ``½ Σ_j mean (Q_j(s, a) − y)²``;
* actor:   ``mean (α log π(ã|s) − min_j Q_j(s, ã))``, ``ã ~ π(·|s)`` reparameterised, with the critic
  just updated;
* temperature: ``−log α · mean (log π(ã|s) + H_target)``, so ``α`` shrinks while the policy's entropy
  is above the target and grows while it is below; ``H_target = target_entropy_scale · action_dim``
  (default ``−action_dim``);
* targets: ``θ' ← τ θ + (1 − τ) θ'`` every ``target_update_every`` gradient steps.

# Important: what goes into the buffer.
# * ``next_obs`` is ``info["final_observation"]``, the observation *before* the env's auto-reset: on the
#   step that ends an episode the env already returns the next episode's first observation, which
#   belongs to another episode. For the centralised critic ``next_state`` is likewise
#   ``info["final_global_state"]``.
# * ``done`` is the agent's ``terminated`` only (task end or the agent's loss). A time-limit truncation
#   is not terminal: its target bootstraps from the final observation.
# * ``mask`` is whether the agent was alive *before* the step. Dead agents and inactive slots still
#   occupy rows (every insert has the fixed shape ``E·N``), but every loss and statistic is a mean over
#   masked rows only, so they change nothing.

Layout. ``E`` environments × ``N`` agent slots are flattened to ``B = E·N`` rows, env-major. One
*update* (the unit of ``run``, of the ``update`` counter and of the runner's logging) is one step of all
``E`` environments, its ``B`` rows inserted into the buffer, then ``updates_per_step`` gradient steps on
uniformly sampled batches (none before ``learning_starts`` env steps; actions are uniform over the Box
until then). ``env_steps`` counts environment steps summed over environments, as in
:mod:`stigmax.algos.mappo`. Everything, the buffer included, lives in one :class:`TrainState` pytree and
runs under ``jit``/``lax.scan``, so a checkpoint of it resumes training exactly.

Returns and metrics are per episode: ``episode/return`` is the sum of rewards over agents and steps (the
scale :func:`stigmax.rollout.make_evaluate` reports); the critics learn per-agent returns.

The actor keeps the call convention of :class:`stigmax.nets.Actor` (``step(carry, obs, reset) -> (carry,
dist)`` with an empty ``(B, 0)`` carry, a distribution with ``sample`` and ``mode``), so
:class:`stigmax.policies.learned.LearnedPolicy` runs a trained SAC actor unchanged (:meth:`SAC.policy`,
:func:`sac_policy`).

Cost and limits. The replay ratio is ``updates_per_step · batch_size / (E·N)`` samples per stored row;
the document's ``agent_steps_per_update`` 10 with batch 256 gives 25.6, i.e. ``E·N / 10`` sequential
gradient steps per env step (102 for 64 arenas of 16 drones): set ``updates_per_step`` to trade sample
efficiency for wall time. The buffer is part of the train state, so checkpoints hold it (about
``buffer_size · (2·F + A + 3) · 4`` bytes, plus ``2·G`` per row for a global critic). Not provided:
multi-device sharding, recurrent actors and running observation normalisation.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from stigmax.algos import curriculum as cur
from stigmax.algos.ppo_core import masked_mean
from stigmax.core import params as P
from stigmax.core.env import MultiAgentEnv, next_global_state
from stigmax.core.spaces import Box
from stigmax.nets.core import MLP, POLICY_GAIN, VALUE_GAIN, kernel_initializer

Array = jax.Array
PyTree = Any

_LOG_2PI = math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)


# ------------------------------------------------------------------------------------------ config
@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Hyper-parameters, validated by :func:`make_config`.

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

    num_envs: int = P.param(16, lo=1, hi=1 << 16, doc="Parallel environments.")
    total_env_steps: int = P.param(
        1_000_000, lo=1, hi=1 << 40, doc="Environment steps to train (summed over environments)."
    )
    buffer_size: int = P.param(
        100_000,
        lo=1,
        hi=1 << 30,
        doc="Replay capacity in agent transitions (rows); the oldest rows are overwritten.",
    )
    batch_size: int = P.param(256, lo=1, hi=1 << 20, doc="Rows per gradient step.")
    learning_starts: int = P.param(
        5_000,
        lo=0,
        hi=2**31 - 1,
        doc="Env steps (summed over envs) of uniform random actions before the first gradient step.",
    )
    agent_steps_per_update: float = P.param(
        10.0,
        lo=1e-3,
        hi=1e9,
        doc="Agent transitions collected per gradient step (ML-Agents' steps_per_update); sets "
        "updates_per_step = round(num_envs x agents / this), at least 1, when that is 0.",
    )
    updates_per_step: int = P.param(
        0,
        lo=0,
        hi=100_000,
        doc="Gradient steps per step of all envs; 0 = derived from agent_steps_per_update.",
    )
    gamma: float = P.param(0.99, lo=0.0, hi=1.0, doc="Discount.")
    tau: float = P.param(0.005, lo=0.0, hi=1.0, doc="Polyak rate of the target critics.")
    target_update_every: int = P.param(
        1, lo=1, hi=100_000, doc="Gradient steps between Polyak updates."
    )
    actor_lr: float = P.param(3e-4, lo=0.0, hi=1.0, doc="Actor Adam learning rate.")
    critic_lr: float = P.param(3e-4, lo=0.0, hi=1.0, doc="Critic Adam learning rate.")
    alpha_lr: float = P.param(3e-4, lo=0.0, hi=1.0, doc="Temperature (log alpha) learning rate.")
    init_alpha: float = P.param(1e-2, lo=1e-8, hi=1e4, doc="Initial (or fixed) temperature.")
    autotune_alpha: bool = P.param(
        True, doc="Learn log alpha to match the target entropy; False keeps alpha = init_alpha."
    )
    target_entropy_scale: float = P.param(
        -1.0, lo=-100.0, hi=100.0, doc="Target entropy per action dimension (target = this x dim)."
    )
    adam_eps: float = P.param(1e-8, lo=0.0, hi=1.0, doc="Adam epsilon.")
    max_grad_norm: float = P.param(
        0.0, lo=0.0, hi=1e6, doc="Global gradient-norm clip per network; 0 = none."
    )
    hidden: str = P.param(
        "256,128,64", doc="Hidden widths of actor and critic MLPs, comma-separated (or a list)."
    )
    activation: str = P.param(
        "relu", choices=("relu", "tanh", "elu", "gelu"), doc="MLP activation."
    )
    layer_norm: bool = P.param(False, doc="LayerNorm on the input and after each hidden layer.")
    kernel_init: str = P.param(
        "uniform",
        choices=("uniform", "orthogonal"),
        doc="uniform = U(+-1/sqrt(fan_in)), PyTorch's Linear default that SB3 and CleanRL SAC use; "
        "orthogonal = the MAPPO networks' init (stigmax.nets.core: ReLU gain, heads 0.01 and 1).",
    )
    log_std_min: float = P.param(-5.0, lo=-20.0, hi=10.0, doc="Lower bound of the log-std.")
    log_std_max: float = P.param(2.0, lo=-20.0, hi=10.0, doc="Upper bound of the log-std.")
    critic_input: str = P.param(
        "local",
        choices=("local", "global"),
        doc="local = Q(obs, action); global = Q(global state, obs, action) (centralised critic).",
    )

    @property
    def hidden_sizes(self) -> tuple[int, ...]:
        """``hidden`` as a tuple of widths."""
        return P.parse_widths(self.hidden, "sac")


def make_config(overrides: Mapping[str, Any] | None = None) -> SACConfig:
    """A validated :class:`SACConfig`; unknown keys and bad values raise naming the field."""
    overrides = dict(overrides or {})
    if isinstance(overrides.get("hidden"), (list, tuple)):
        overrides["hidden"] = ",".join(str(h) for h in overrides["hidden"])
    cfg = P.apply(SACConfig(), overrides, "sac")
    hidden = P.parse_widths(cfg.hidden, "sac")
    cfg = dataclasses.replace(cfg, hidden=",".join(str(h) for h in hidden))
    if cfg.log_std_min >= cfg.log_std_max:
        raise ValueError(
            f"sac: 'log_std_min' = {cfg.log_std_min} must be below 'log_std_max' = "
            f"{cfg.log_std_max}"
        )
    if cfg.batch_size > cfg.buffer_size:
        raise ValueError(
            f"sac: 'batch_size' = {cfg.batch_size} must not exceed 'buffer_size' = "
            f"{cfg.buffer_size}"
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


class SquashedGaussianActor(nn.Module):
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
        self.torso = MLP(
            tuple(self.hidden),
            self.activation,
            layer_norm=self.layer_norm,
            input_norm=self.layer_norm,
            kernel_init=self.kernel_init,
        )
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

    def __call__(self, carry: Array, obs: Array, resets: Array) -> tuple[Array, TanhNormal]:
        """Sequence form ``(carry, obs (T, B, F), resets) -> (carry, dist (T, B))``; no memory."""
        return carry, self.dist(obs)

    def step(self, carry: Array, obs: Array, reset: Array) -> tuple[Array, TanhNormal]:
        """``carry (B, 0), obs (B, F), reset (B,) -> (carry, dist (B,))``."""
        return carry, self.dist(obs)

    def initialize_carry(self, batch: int) -> Array:
        """The empty ``(batch, 0)`` carry of a feed-forward actor."""
        return jnp.zeros((batch, 0), jnp.float32)


class QNetwork(nn.Module):
    """One Q-function: MLP on the concatenated input → linear head: ``(..., D) -> (...)``."""

    hidden: Sequence[int] = (256, 128, 64)
    activation: str = "relu"
    layer_norm: bool = False
    kernel_init: str = "uniform"

    @nn.compact
    def __call__(self, x: Array) -> Array:
        h = MLP(
            tuple(self.hidden),
            self.activation,
            layer_norm=self.layer_norm,
            input_norm=self.layer_norm,
            kernel_init=self.kernel_init,
        )(x)
        q = nn.Dense(
            1,
            kernel_init=kernel_initializer(self.kernel_init, VALUE_GAIN),
            bias_init=nn.initializers.zeros,
        )(h)
        return q[..., 0]


class TwinQ(nn.Module):
    """``num_qs`` independently initialised :class:`QNetwork` s: ``(inputs (..., D), action (..., A))
    -> (num_qs, ...)``.

    Written as separate submodules (``q_0``, ``q_1``, ...) rather than ``nn.vmap`` over one: the lifted
    init compiled about 3x slower on CPU, and at these widths the two matmuls cost the same as one
    batched one.
    """

    hidden: Sequence[int] = (256, 128, 64)
    activation: str = "relu"
    layer_norm: bool = False
    kernel_init: str = "uniform"
    num_qs: int = 2

    @nn.compact
    def __call__(self, inputs: Array, action: Array) -> Array:
        x = jnp.concatenate([inputs, action], axis=-1)
        return jnp.stack(
            [
                QNetwork(
                    tuple(self.hidden),
                    self.activation,
                    self.layer_norm,
                    self.kernel_init,
                    name=f"q_{i}",
                )(x)
                for i in range(self.num_qs)
            ]
        )


def box_bounds(env: MultiAgentEnv) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The finite ``(low, high)`` of a 1-D Box action space, as tuples.

    Raises:
        ValueError: for a non-Box space, a Box that is not 1-D, or one with infinite or empty bounds.
    """
    space = env.action_space()
    if not isinstance(space, Box) or len(space.shape) != 1:
        raise ValueError(
            f"SAC needs a 1-D Box action space; {env.env_id} has {space!r} (use MAPPO for "
            f"Discrete and MultiDiscrete actions)"
        )
    low = np.broadcast_to(np.asarray(space.low, np.float32), space.shape)
    high = np.broadcast_to(np.asarray(space.high, np.float32), space.shape)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)):
        raise ValueError(
            f"SAC squashes actions into the Box, so its bounds must be finite with high > low; "
            f"{env.env_id} has low={low.tolist()}, high={high.tolist()}"
        )
    return tuple(float(x) for x in low), tuple(float(x) for x in high)


def default_networks(env: MultiAgentEnv, config: SACConfig) -> tuple[nn.Module, nn.Module]:
    """The actor and twin critic for ``env``'s Box and ``config``'s sizes."""
    low, high = box_bounds(env)
    kwargs = dict(
        hidden=config.hidden_sizes,
        activation=config.activation,
        layer_norm=config.layer_norm,
        kernel_init=config.kernel_init,
    )
    actor = SquashedGaussianActor(
        action_dim=len(low),
        low=low,
        high=high,
        log_std_min=config.log_std_min,
        log_std_max=config.log_std_max,
        **kwargs,
    )
    return actor, TwinQ(**kwargs)


def polyak(online: PyTree, target: PyTree, tau: float | Array) -> PyTree:
    """``tau · online + (1 − tau) · target``, leaf by leaf (``tau = 1`` copies ``online``)."""
    return jax.tree_util.tree_map(lambda o, t: tau * o + (1.0 - tau) * t, online, target)


def temperature_loss(
    log_alpha: Array, log_prob: Array, mask: Array, target_entropy: float | Array
) -> Array:
    """``−log α · mean(log π + H_target)`` over masked rows; its gradient moves ``log α`` up while the
    policy's entropy ``−mean(log π)`` is below the target and down while it is above."""
    return -log_alpha * masked_mean(jax.lax.stop_gradient(log_prob) + target_entropy, mask)


# ------------------------------------------------------------------------------------------ replay
@struct.dataclass
class ReplayBuffer:
    """A fixed-capacity ring buffer of transitions, as one pytree (checkpointable, jittable).

    ``data`` maps field names to arrays ``(capacity, ...)``. :meth:`add` writes a batch of rows at
    ``ptr`` (wrapping around, overwriting the oldest rows once full); :meth:`sample` draws rows
    uniformly, with replacement, among the ``size`` filled ones.
    """

    data: dict[str, Array]
    ptr: Array  # () int32 next row to write
    size: Array  # () int32 rows filled, at most capacity

    @classmethod
    def create(cls, capacity: int, example: Mapping[str, Any]) -> ReplayBuffer:
        """An empty buffer whose rows have the shapes and dtypes of ``example`` (one row, no batch)."""
        data = {
            k: jnp.zeros((capacity, *jnp.shape(v)), jnp.asarray(v).dtype)
            for k, v in example.items()
        }
        return cls(data=data, ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))

    @property
    def capacity(self) -> int:
        return int(next(iter(self.data.values())).shape[0])

    def add(self, rows: Mapping[str, Array]) -> ReplayBuffer:
        """Writes ``rows`` (every leaf ``(n, ...)``, ``n <= capacity``) after the newest row."""
        n = int(next(iter(rows.values())).shape[0])
        cap = self.capacity
        if n > cap:
            raise ValueError(
                f"replay buffer: one insert of {n} rows exceeds the capacity {cap}; raise "
                f"'buffer_size' to at least num_envs x num_agents"
            )
        idx = (self.ptr + jnp.arange(n, dtype=jnp.int32)) % cap
        data = {k: v.at[idx].set(jnp.asarray(rows[k], v.dtype)) for k, v in self.data.items()}
        return self.replace(
            data=data, ptr=(self.ptr + n) % cap, size=jnp.minimum(self.size + n, cap)
        )

    def sample(self, key: Array, batch_size: int) -> dict[str, Array]:
        """``batch_size`` rows drawn uniformly among the filled ones (row 0 while empty)."""
        idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(self.size, 1))
        return {k: jnp.take(v, idx, axis=0) for k, v in self.data.items()}


# ------------------------------------------------------------------------------------------ state
@struct.dataclass
class RunnerState:
    """The environments between steps."""

    env_state: Any  # batched env state, leaves (E, ...)
    obs: Array  # (E, N, F)
    # (E, N, G) global state of `obs` for a global critic; None for a local one (orbax cannot save the
    # zero-size arrays an empty placeholder would be).
    state: Array | None
    ep_return: Array  # (E,) float32 return so far of the running episode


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


def _adam(lr: float, config: SACConfig) -> optax.GradientTransformation:
    tx = optax.adam(lr, eps=config.adam_eps)
    if config.max_grad_norm > 0:
        tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), tx)
    return tx


# ------------------------------------------------------------------------------------------ trainer
class SAC:
    """A multi-agent SAC trainer for one env, config, curriculum and pair of networks.

    ``init(key)`` builds a :class:`TrainState`; ``update(state)`` steps every env once, stores the
    transitions and runs the gradient steps; ``run(state, n)`` runs ``n`` updates in one ``lax.scan``
    (``train`` is the same); :func:`make_train` wraps them into one pure ``train(key)``. All jittable.
    The attributes the training runner reads (``steps_per_update``, ``num_updates``, ``num_agents``,
    ``tables``, ``stage_params``, ``actor``, ``metric_names``) mean what they mean on
    :class:`stigmax.algos.mappo.MAPPO`.

    Args:
        env: an env with a 1-D, bounded Box action space.
        config: hyper-parameters (default :class:`SACConfig`).
        curriculum: stages of env params within one phase (default: one stage).
        actor: actor module (default :func:`default_networks`); the
            :class:`SquashedGaussianActor` interface (``dist(obs)`` returning a :class:`TanhNormal`-like
            distribution with ``sample_and_log_prob``).
        critic: critic module, ``(inputs, action) -> (num_qs, ...)``.
    """

    CARRIED_FIELDS = (*LEARNER_FIELDS, "buffer")
    """The :class:`TrainState` fields a curriculum phase switch keeps (``stigmax.train.transfer``):
    the learner and its replay buffer (off-policy rows stay valid across env changes)."""

    def __init__(
        self,
        env: MultiAgentEnv,
        config: SACConfig | None = None,
        curriculum: cur.Curriculum | None = None,
        actor: nn.Module | None = None,
        critic: nn.Module | None = None,
    ):
        self.env = env
        self.config = config = config or SACConfig()
        default_actor, default_critic = default_networks(env, config)
        self.actor = actor if actor is not None else default_actor
        self.critic = critic if critic is not None else default_critic
        self.num_agents = env.num_agents
        self.action_dim = len(box_bounds(env)[0])
        self.batch = config.num_envs * env.num_agents
        if self.batch > config.buffer_size:
            raise ValueError(
                f"sac: 'buffer_size' = {config.buffer_size} must hold one step of every env: at "
                f"least num_envs x agents = {self.batch}"
            )
        self.updates_per_step = config.updates_per_step or max(
            1, round(self.batch / config.agent_steps_per_update)
        )
        self.steps_per_update = config.num_envs  # env steps per update, as MAPPO counts them
        self.num_updates = max(1, config.total_env_steps // self.steps_per_update)
        self.target_entropy = float(config.target_entropy_scale * self.action_dim)
        self.curriculum = curriculum or cur.Curriculum.single()
        if len(cur.split_phases(self.curriculum)) > 1:
            raise ValueError(
                "this curriculum changes env_config or num_envs between stages (several phases); "
                "one trainer runs one phase: give each phase its own SAC"
            )
        self.metric_names = self._metric_names()
        self.tables = cur.compile_curriculum(self.curriculum, env, self.metric_names)
        self.actor_tx = _adam(config.actor_lr, config)
        self.critic_tx = _adam(config.critic_lr, config)
        self.alpha_tx = optax.adam(config.alpha_lr, eps=config.adam_eps)

    # ---------------------------------------------------------------- helpers
    def _metric_names(self) -> tuple[str, ...]:
        key = jax.random.PRNGKey(0)
        _obs, state = jax.eval_shape(self.env.reset, key)
        actions = jax.eval_shape(lambda: self.env.action_space().sample(key, self.num_agents))
        info = jax.eval_shape(self.env.step, key, state, actions)[5]
        return (*sorted(info["metrics"]), cur.RETURN_METRIC)

    def stage_params(self, stage: Array) -> Any:
        """The env params of a curriculum stage (traced)."""
        return self.tables.stage_params(stage)

    def _global(self) -> bool:
        return self.config.critic_input == "global"

    def _state_of(self, obs: Array, env_state: Any, params: Any) -> Array | None:
        """The critic's extra input for ``obs`` ``(E, N, F)``: the global state, or None."""
        if not self._global():
            return None
        return jax.vmap(self.env.global_state, in_axes=(0, None))(env_state, params)

    def _flat(self, x: Array) -> Array:
        return x.reshape((self.batch, *x.shape[2:]))

    def critic_inputs(self, obs: Array, state: Array | None) -> Array:
        """What the critics read besides the action: ``obs``, or ``state ⊕ obs`` (global critic)."""
        return jnp.concatenate([state, obs], axis=-1) if self._global() else obs

    def policy(self, actor_params: PyTree, deterministic: bool = True) -> Any:
        """The trained actor as a :class:`stigmax.policies.base.Policy` (greedy ``tanh(mean)`` by
        default), for :func:`stigmax.rollout.evaluate`, rendering and export."""
        from stigmax.policies.learned import LearnedPolicy

        return LearnedPolicy(self.env, self.actor, actor_params, deterministic)

    # ---------------------------------------------------------------- init
    def _fresh_runner(self, key: Array, params: Any) -> RunnerState:
        e = self.config.num_envs
        obs, env_state = self.env.reset_batch(jax.random.split(key, e), params)
        return RunnerState(
            env_state=env_state,
            obs=obs,
            state=self._state_of(obs, env_state, params),
            ep_return=jnp.zeros((e,), jnp.float32),
        )

    def init(self, key: Array) -> TrainState:
        """A fresh state: initialised networks (targets = online), optimisers, empty buffer, stage 0."""
        cfg = self.config
        k_actor, k_critic, k_env, k_next = jax.random.split(key, 4)
        params = self.stage_params(jnp.zeros((), jnp.int32))
        runner = self._fresh_runner(k_env, params)
        obs = self._flat(runner.obs)
        state = self._flat(runner.state) if self._global() else None
        action = jnp.zeros((self.batch, self.action_dim), jnp.float32)
        actor_params = self.actor.init(k_actor, obs, method="dist")
        critic_params = self.critic.init(k_critic, self.critic_inputs(obs, state), action)
        log_alpha = jnp.asarray(math.log(cfg.init_alpha), jnp.float32)
        example = {
            "obs": obs[0],
            "action": action[0],
            "reward": jnp.zeros((), jnp.float32),
            "next_obs": obs[0],
            "done": jnp.zeros((), jnp.float32),
            "mask": jnp.zeros((), bool),
        }
        if self._global():
            example.update(state=state[0], next_state=state[0])
        return TrainState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=jax.tree_util.tree_map(jnp.copy, critic_params),
            log_alpha=log_alpha,
            actor_opt=self.actor_tx.init(actor_params),
            critic_opt=self.critic_tx.init(critic_params),
            alpha_opt=self.alpha_tx.init(log_alpha),
            buffer=ReplayBuffer.create(cfg.buffer_size, example),
            runner=runner,
            curriculum=cur.init_curriculum_state(self.tables),
            key=k_next,
            update=jnp.zeros((), jnp.int32),
            env_steps=jnp.zeros((), jnp.int32),
            grad_steps=jnp.zeros((), jnp.int32),
        )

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

    def critic_loss(
        self, critic_params: PyTree, batch: Mapping[str, Array], target: Array
    ) -> tuple[Array, Array]:
        """``½ Σ_j mean_mask (Q_j(s, a) − y)²`` and the critics' mean Q over masked rows."""
        inputs = self.critic_inputs(batch["obs"], batch.get("state"))
        q = self.critic.apply(critic_params, inputs, batch["action"])  # (num_qs, batch)
        mask = batch["mask"]
        loss = 0.5 * jnp.sum(jax.vmap(lambda qj: masked_mean(jnp.square(qj - target), mask))(q))
        return loss, masked_mean(jnp.mean(q, axis=0), mask)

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
        (c_loss, q_mean), g_critic = jax.value_and_grad(self.critic_loss, has_aux=True)(
            learner["critic_params"], batch, target
        )
        up, learner["critic_opt"] = self.critic_tx.update(
            g_critic, learner["critic_opt"], learner["critic_params"]
        )
        learner["critic_params"] = optax.apply_updates(learner["critic_params"], up)

        (a_loss, logp), g_actor = jax.value_and_grad(self.actor_loss, has_aux=True)(
            learner["actor_params"], learner["critic_params"], learner["log_alpha"], batch, k_actor
        )
        up, learner["actor_opt"] = self.actor_tx.update(
            g_actor, learner["actor_opt"], learner["actor_params"]
        )
        learner["actor_params"] = optax.apply_updates(learner["actor_params"], up)

        t_loss, g_alpha = jax.value_and_grad(temperature_loss)(
            learner["log_alpha"], logp, mask, self.target_entropy
        )
        if cfg.autotune_alpha:
            up, learner["alpha_opt"] = self.alpha_tx.update(
                g_alpha, learner["alpha_opt"], learner["log_alpha"]
            )
            learner["log_alpha"] = optax.apply_updates(learner["log_alpha"], up)

        grad_steps = learner["grad_steps"] + 1
        learner["grad_steps"] = grad_steps
        tau = jnp.where(grad_steps % cfg.target_update_every == 0, cfg.tau, 0.0)
        learner["target_critic_params"] = polyak(
            learner["critic_params"], learner["target_critic_params"], tau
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

    def _learn(
        self, learner: dict[str, Any], buffer: ReplayBuffer, key: Array
    ) -> tuple[dict[str, Any], dict[str, Array]]:
        """``updates_per_step`` gradient steps, each on a fresh uniform batch; mean metrics."""

        def body(learner: dict[str, Any], k: Array) -> tuple[dict[str, Any], dict[str, Array]]:
            k_sample, k_step = jax.random.split(k)
            batch = buffer.sample(k_sample, self.config.batch_size)
            return self.learn_step(learner, batch, k_step)

        learner, infos = jax.lax.scan(body, learner, jax.random.split(key, self.updates_per_step))
        return learner, jax.tree_util.tree_map(jnp.mean, infos)

    # ---------------------------------------------------------------- update
    def _env_step(
        self, ts: TrainState, key: Array, params: Any
    ) -> tuple[RunnerState, dict[str, Array], Array, Array]:
        """Steps every env once: the runner after it, the ``B`` replay rows, episode records, dones."""
        cfg, e, n = self.config, self.config.num_envs, self.num_agents
        runner = ts.runner
        k_act, k_rand, k_env = jax.random.split(key, 3)
        obs = self._flat(runner.obs)
        alive = self._flat(jax.vmap(self.env.alive_of)(runner.env_state))
        dist = self.actor.apply(ts.actor_params, obs, method="dist")
        random_action = self.env.action_space().sample(k_rand, self.batch)
        action = jnp.where(ts.env_steps < cfg.learning_starts, random_action, dist.sample(k_act))
        next_obs, env_state, reward, terminated, _truncated, info = self.env.step_batch(
            jax.random.split(k_env, e), runner.env_state, action.reshape((e, n, -1)), params
        )
        rows = {
            "obs": obs,
            "action": action,
            "reward": self._flat(reward),
            # The observation before any auto-reset: the true next observation of an episode's last step.
            "next_obs": self._flat(info["final_observation"]),
            # Terminations only: a truncated (time-limit) step bootstraps from its final observation.
            "done": self._flat(terminated).astype(jnp.float32),
            "mask": alive,
        }
        done = info["episode_done"]  # (E,)
        next_state = runner.state
        if self._global():
            rows["state"] = self._flat(runner.state)
            rows["next_state"] = self._flat(info["final_global_state"])
            next_state = next_global_state(
                done,
                info["final_global_state"],
                lambda: self._state_of(next_obs, env_state, params),
            )
        ep_return = runner.ep_return + jnp.sum(reward, axis=1)
        records = cur.episode_records(self.metric_names, info["metrics"], ep_return)
        runner = RunnerState(
            env_state=env_state,
            obs=next_obs,
            state=next_state,
            ep_return=jnp.where(done, 0.0, ep_return),
        )
        return runner, rows, records, done

    def update(self, ts: TrainState) -> tuple[TrainState, dict[str, Array]]:
        """One step of every env, its transitions stored, then ``updates_per_step`` gradient steps
        (once ``learning_starts`` env steps have been collected); curriculum bookkeeping."""
        cfg = self.config
        key, k_step, k_learn, k_reset = jax.random.split(ts.key, 4)
        params = self.stage_params(ts.curriculum.stage)
        runner, rows, records, dones = self._env_step(ts, k_step, params)
        buffer = ts.buffer.add(rows)
        env_steps = ts.env_steps + self.steps_per_update

        learner = {f: getattr(ts, f) for f in LEARNER_FIELDS}
        # The same test as the random actions': the first `learning_starts` env steps only collect.
        learning = (ts.env_steps >= cfg.learning_starts) & (buffer.size >= cfg.batch_size)
        zeros = {k: jnp.zeros((), jnp.float32) for k in LEARN_METRICS}
        learner, learn_info = jax.lax.cond(
            learning,
            lambda: self._learn(learner, buffer, k_learn),
            lambda: (learner, {**zeros, "alpha": jnp.exp(learner["log_alpha"])}),
        )

        cstate, promote = cur.step_curriculum(
            ts.curriculum, self.tables, records, dones, self.steps_per_update
        )
        # On promotion every env restarts under the new stage's params; the buffer keeps its rows.
        runner = jax.lax.cond(
            promote,
            lambda: self._fresh_runner(k_reset, self.stage_params(cstate.stage)),
            lambda: runner,
        )
        n_done = jnp.sum(dones)
        episode_means = cur.episode_means(self.metric_names, records, dones)
        metrics = {
            **learn_info,
            "learning": learning.astype(jnp.float32),
            "reward_mean": masked_mean(rows["reward"], rows["mask"]),
            "alive_share": jnp.mean(rows["mask"].astype(jnp.float32)),
            "buffer_size": buffer.size.astype(jnp.float32),
            "episodes": n_done.astype(jnp.float32),
            "stage": cstate.stage.astype(jnp.float32),
            "promoted": promote.astype(jnp.float32),
            **episode_means,
        }
        new_ts = ts.replace(
            **learner,
            buffer=buffer,
            runner=runner,
            curriculum=cstate,
            key=key,
            update=ts.update + 1,
            env_steps=env_steps,
        )
        return new_ts, metrics

    def run(self, ts: TrainState, num_updates: int) -> tuple[TrainState, dict[str, Array]]:
        """``num_updates`` updates in one ``lax.scan``; metrics stacked ``(num_updates,)``."""
        return jax.lax.scan(lambda s, _: self.update(s), ts, None, length=num_updates)

    train = run


def sac_policy(
    env: MultiAgentEnv,
    actor_params: PyTree,
    config: SACConfig | Mapping[str, Any] | None = None,
    deterministic: bool = True,
    actor: nn.Module | None = None,
) -> Any:
    """A trained SAC actor as a :class:`stigmax.policies.base.Policy`, without a trainer.

    For evaluation code that has only the parameters (e.g. from a checkpoint's ``actor_params``) and
    the config they were trained with: the actor is rebuilt by :func:`default_networks` (or given).
    ``deterministic`` acts with ``tanh(mean)`` rescaled to the Box; otherwise actions are sampled.
    """
    from stigmax.policies.learned import LearnedPolicy

    if not isinstance(config, SACConfig):
        config = make_config(config)
    if actor is None:
        actor = default_networks(env, config)[0]
    return LearnedPolicy(env, actor, actor_params, deterministic)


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
    if not isinstance(config, SACConfig):
        config = make_config(config)
    if env is None:
        raise ValueError("sac: make_train needs an env with a Box action space")
    trainer = SAC(env, config, curriculum, actor, critic)

    def train(key: Array) -> tuple[TrainState, dict[str, Array]]:
        return trainer.run(trainer.init(key), trainer.num_updates)

    train.trainer = trainer  # type: ignore[attr-defined]
    return train
