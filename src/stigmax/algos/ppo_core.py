"""The PPO pieces every (recurrent) MAPPO/IPPO trainer shares, each written and tested once.

GAE, value normalisation, advantage normalisation, the clipped losses with death masking, the optimiser,
and the cutting of rollouts into training chunks for recurrent networks. All functions are pure and
jittable; arrays are time-major ``(T, B, ...)`` with ``B`` a flattened batch of (environment, agent)
pairs. Defaults follow the MAPPO reference (``shared/MAPPO_NOTES.md``).

# Important: the done conventions, as this module and :mod:`stigmax.nets.core` use them.
#
# * ``dones[t]`` (GAE) — the agent's episode *terminated at* step ``t``: the env's ``terminated`` returned
#   by the step that consumed ``obs[t]`` (task end or death). It zeroes the bootstrap ``next_values[t]`` and
#   cuts the recursion.
# * ``truncated[t]`` (GAE) — the time limit cut the episode after step ``t``. The future is *not* zero, so
#   the caller passes ``next_values[t] = V(final_observation[t])`` (the env's ``info["final_observation"]``,
#   the observation before the auto-reset) and ``dones[t] = False``; ``truncated[t]`` only cuts the
#   recursion, so the next episode's advantages do not leak into this one.
# * ``resets[t]`` (recurrent networks) — ``xs[t]`` is the first observation of an episode, i.e. the
#   episode ended at step ``t - 1``; the hidden state is zeroed before step ``t``.
#
# So the done *after* a step feeds GAE; the done *before* a step resets the hidden state.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

Array = jax.Array
PyTree = Any


def masked_mean(x: Array, mask: Array | None = None) -> Array:
    """Mean of ``x`` over entries where ``mask`` is True (all entries when ``mask`` is None).

    Masked-out entries are replaced before reducing, so even NaN or inf there cannot leak in; an all-False
    mask gives 0 rather than NaN.
    """
    if mask is None:
        return jnp.mean(x)
    mask = jnp.broadcast_to(mask, x.shape)
    total = jnp.sum(jnp.where(mask, x, 0.0))
    return total / jnp.maximum(jnp.sum(mask), 1)


# ------------------------------------------------------------------------------------------ GAE
def gae(
    rewards: Array,
    values: Array,
    next_values: Array,
    dones: Array,
    gamma: float = 0.99,
    lam: float = 0.95,
    *,
    truncated: Array | None = None,
) -> tuple[Array, Array]:
    """Generalised advantage estimation, by a reverse ``lax.scan`` over time.

    With ``d = dones``, ``c = truncated``::

        delta[t]     = r[t] + gamma * (1 - d[t]) * next_values[t] - values[t]
        advantage[t] = delta[t] + gamma * lam * (1 - d[t]) * (1 - c[t]) * advantage[t + 1]
        advantage[T] = 0

    ``next_values`` is passed separately rather than read off ``values[t + 1]`` because, with auto-reset,
    the next stored observation after an episode end belongs to the *next* episode. The usual way to build
    it is :func:`next_values_from` (``values[1:]`` plus the critic's value after the last step), then
    overwrite truncated steps with the value of the final observation.

    Args:
        rewards: ``(T, B)`` rewards of step ``t``.
        values: ``(T, B)`` ``V(s_t)``, de-normalised (raw return scale).
        next_values: ``(T, B)`` ``V(s_{t+1})`` of the same episode: the bootstrap of step ``t``. For a
            truncated step, the value of the observation before the auto-reset.
        dones: ``(T, B)`` bool, True where the episode *terminated at* step ``t`` (the env's
            ``terminated``): the bootstrap is zeroed and the recursion cut.
        gamma: discount.
        lam: GAE λ.
        truncated: optional ``(T, B)`` bool, True where a time limit ended the episode at step ``t``:
            the recursion is cut, the bootstrap ``next_values[t]`` kept. Pass ``dones=False`` there.

    Returns:
        ``(advantages (T, B), returns (T, B))`` with ``returns = advantages + values``, the critic's target.
    """
    not_done = 1.0 - dones.astype(jnp.float32)
    deltas = rewards + gamma * not_done * next_values - values  # (T, B)
    carry_on = not_done
    if truncated is not None:
        carry_on = carry_on * (1.0 - truncated.astype(jnp.float32))
    discounts = gamma * lam * carry_on  # (T, B)

    def backward(next_adv: Array, step: tuple[Array, Array]) -> tuple[Array, Array]:
        delta, discount = step
        adv = delta + discount * next_adv
        return adv, adv

    _, advantages = jax.lax.scan(
        backward, jnp.zeros_like(deltas[0]), (deltas, discounts), reverse=True
    )
    return advantages, advantages + values


def next_values_from(values: Array, last_values: Array) -> Array:
    """``values[1:]`` followed by ``last_values``: ``(T, B), (B,) -> (T, B)`` bootstraps for :func:`gae`.

    ``last_values`` is the critic's value of the observation after the rollout's last step (with the
    hidden state carried on). Where a step was truncated the entry belongs to the next episode and must be
    replaced, e.g. ``jnp.where(truncated, values_of_final_obs, next_values_from(values, last))``.
    """
    return jnp.concatenate([values[1:], last_values[None]], axis=0)


# ------------------------------------------------------------------------------------------ value norm
@struct.dataclass
class RunningMoments:
    """Exponential moving moments of the returns, not yet debiased."""

    mean: Array  # () float32, EMA of x
    mean_sq: Array  # () float32, EMA of x²
    debias: Array  # () float32, EMA of 1: the weight accumulated since the zero start


@struct.dataclass
class ValueNormalizer:
    """Running normalisation of value targets (MAPPO's ``ValueNorm``), with debiasing.

    The critic predicts normalised values; returns are stored raw and normalised only to form its target,
    and its predictions are de-normalised before GAE. Moments are exponential moving averages started at
    zero; dividing by the EMA of 1 (``debias``) removes that start's pull, so the very first update already
    gives the batch's own mean. The variance is floored so a near-constant return does not blow the
    normalised targets up.

    Attributes:
        decay: EMA decay per :meth:`update` call (0.99999 in the reference: nearly a running average).
        var_floor: lower bound on the variance (1e-2 in the reference).
        debias_floor: lower bound on ``debias``, so normalising before any update does not divide by 0.
    """

    decay: float = struct.field(pytree_node=False, default=0.99999)
    var_floor: float = struct.field(pytree_node=False, default=1e-2)
    debias_floor: float = struct.field(pytree_node=False, default=1e-5)

    def init(self) -> RunningMoments:
        """Zero moments (the normaliser is the identity up to the variance floor until updated)."""
        zero = jnp.zeros((), jnp.float32)
        return RunningMoments(mean=zero, mean_sq=zero, debias=zero)

    def update(self, stats: RunningMoments, x: Array, mask: Array | None = None) -> RunningMoments:
        """Folds the mean and mean square of ``x`` (over ``mask``-True entries) into ``stats``.

        A batch with no True entry (every agent dead) leaves ``stats`` unchanged instead of pulling the
        moments towards zero.
        """
        x = x.astype(jnp.float32)
        if mask is None:
            mask = jnp.ones(x.shape, bool)
        mask = jnp.broadcast_to(mask, x.shape)
        batch_mean = masked_mean(x, mask)
        batch_mean_sq = masked_mean(jnp.square(jnp.where(mask, x, 0.0)), mask)
        w = jnp.where(jnp.any(mask), jnp.float32(self.decay), jnp.float32(1.0))
        return RunningMoments(
            mean=w * stats.mean + (1.0 - w) * batch_mean,
            mean_sq=w * stats.mean_sq + (1.0 - w) * batch_mean_sq,
            debias=w * stats.debias + (1.0 - w),
        )

    def mean_var(self, stats: RunningMoments) -> tuple[Array, Array]:
        """Debiased ``(mean, variance)``; the variance floored at :attr:`var_floor`."""
        debias = jnp.maximum(stats.debias, self.debias_floor)
        mean = stats.mean / debias
        var = jnp.maximum(stats.mean_sq / debias - jnp.square(mean), self.var_floor)
        return mean, var

    def normalize(self, stats: RunningMoments, x: Array) -> Array:
        """``(x - mean) / std``: raw returns to the critic's scale."""
        mean, var = self.mean_var(stats)
        return (x - mean) * jax.lax.rsqrt(var)

    def denormalize(self, stats: RunningMoments, x: Array) -> Array:
        """``x * std + mean``: the critic's outputs back to the raw return scale (before GAE)."""
        mean, var = self.mean_var(stats)
        return x * jnp.sqrt(var) + mean


def normalize_advantages(advantages: Array, mask: Array | None = None, eps: float = 1e-5) -> Array:
    """Standardises advantages over the whole batch, using only ``mask``-True entries (active agents).

    Dead agents' advantages would otherwise shift the mean and shrink the spread. Masked-out entries are
    returned as 0. ``eps`` (the reference's 1e-5) is added to the population standard deviation.
    """
    if mask is None:
        mask = jnp.ones(advantages.shape, bool)
    mask = jnp.broadcast_to(mask, advantages.shape)
    mean = masked_mean(advantages, mask)
    centred = jnp.where(mask, advantages - mean, 0.0)
    std = jnp.sqrt(masked_mean(jnp.square(centred), mask))
    return centred / (std + eps)


# ------------------------------------------------------------------------------------------ losses
@struct.dataclass
class LossInfo:
    """Per-update diagnostics, each a scalar mean over the active (mask True) entries."""

    policy_loss: Array  # () clipped-surrogate loss (to minimise)
    value_loss: Array  # () clipped Huber value loss, before ``vf_coef``
    entropy: Array  # () mean policy entropy, before ``ent_coef``
    approx_kl: Array  # () estimate of KL(old || new): mean of (ratio - 1) - log ratio
    clip_fraction: Array  # () share of entries whose ratio left [1 - clip_eps, 1 + clip_eps]
    reverse_kl: Array  # () estimate of KL(new || old): mean of ratio * log ratio - (ratio - 1)


def huber(x: Array, delta: float) -> Array:
    """Elementwise Huber loss of the error ``x``: ``x²/2`` inside ``±delta``, linear outside.

    Symmetric in ``x``. (The MAPPO reference's version tests ``e > delta`` for the linear branch and so
    gives 0 for errors below ``-delta``.)
    """
    abs_x = jnp.abs(x)
    return jnp.where(abs_x <= delta, 0.5 * jnp.square(x), delta * (abs_x - 0.5 * delta))


def ppo_losses(
    new_log_prob: Array,
    old_log_prob: Array,
    advantages: Array,
    new_values: Array,
    old_values: Array,
    returns: Array,
    entropy: Array,
    mask: Array | None = None,
    *,
    clip_eps: float = 0.2,
    value_clip: float = 0.2,
    huber_delta: float = 10.0,
    ent_coef: float = 0.01,
    vf_coef: float = 1.0,
    kl_coef: float = 0.0,
) -> tuple[Array, LossInfo]:
    """MAPPO's clipped policy and value losses, averaged over active agents only.

    ``total = policy_loss + vf_coef * value_loss - ent_coef * entropy + kl_coef * reverse_kl`` with

    * ``policy_loss = -mean(min(ratio * A, clip(ratio, 1 ± clip_eps) * A))``, ``ratio = exp(new - old)``;
    * ``value_loss = mean(max(huber(v - R), huber(v_old + clip(v - v_old, ±value_clip) - R)))``;
    * ``reverse_kl = mean(ratio * log ratio - (ratio - 1))``, a penalty on KL(π_new ‖ π_old).

    The reverse-KL term is the search-and-track document's (seeds/002, table 1: coefficient 0.01), a
    soft trust region on top of the clip. It is estimated from the rollout's own actions, which were
    drawn from π_old: ``E_old[r log r] = Σ π_new log(π_new / π_old)`` is exactly KL(new ‖ old) and
    ``E_old[r − 1] = 0``, so the estimator is unbiased, never negative (``r log r ≥ r − 1``), works for
    any action distribution, and needs nothing beyond the stored log-probabilities; its gradient is
    KL's gradient in expectation. ``approx_kl`` is the matching estimator of the forward KL.

    All arrays share one shape (e.g. ``(L, N)`` for a mini-batch of chunks). Values, old values and returns
    must be on one scale: the normalised one when a :class:`ValueNormalizer` is used (normalise the raw
    returns with it). Entries where ``mask`` is False (dead or inactive agents, padding) are replaced before
    any arithmetic, so they change neither the losses nor their gradients, whatever they hold.

    Args:
        new_log_prob: log π_new(a) of the taken actions.
        old_log_prob: log π_old(a) recorded in the rollout.
        advantages: advantages (normalised or not; see :func:`normalize_advantages`).
        new_values: the critic's current predictions.
        old_values: the critic's predictions recorded in the rollout.
        returns: value targets.
        entropy: the current policy's entropy per entry.
        mask: bool, True for entries that count; None counts all.
        clip_eps: ratio clip ε.
        value_clip: how far the value may move from ``old_values`` before the clipped branch takes over.
        huber_delta: Huber δ of the value loss.
        ent_coef: entropy bonus coefficient.
        vf_coef: value loss coefficient (1 with separate actor and critic optimisers).
        kl_coef: reverse-KL penalty coefficient (0 = plain PPO).

    Returns:
        ``(total, LossInfo)``, shaped for ``jax.value_and_grad(..., has_aux=True)``.
    """
    if mask is None:
        mask = jnp.ones(new_log_prob.shape, bool)
    mask = jnp.broadcast_to(mask, new_log_prob.shape)

    def active(x: Array) -> Array:
        # Replacing (not multiplying) keeps inf/NaN in inactive entries out of values and gradients.
        return jnp.where(mask, x, 0.0)

    log_ratio = active(new_log_prob - old_log_prob)
    ratio = jnp.exp(log_ratio)
    adv = active(advantages)
    surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * adv)
    policy_loss = -masked_mean(surrogate, mask)

    v, v_old, ret = active(new_values), active(old_values), active(returns)
    v_clipped = v_old + jnp.clip(v - v_old, -value_clip, value_clip)
    value_err = jnp.maximum(huber(v - ret, huber_delta), huber(v_clipped - ret, huber_delta))
    value_loss = masked_mean(value_err, mask)

    mean_entropy = masked_mean(active(entropy), mask)
    reverse_kl = masked_mean(ratio * log_ratio - (ratio - 1.0), mask)
    total = policy_loss + vf_coef * value_loss - ent_coef * mean_entropy + kl_coef * reverse_kl

    approx_kl = masked_mean(jax.lax.stop_gradient((ratio - 1.0) - log_ratio), mask)
    clipped = jax.lax.stop_gradient(jnp.abs(ratio - 1.0) > clip_eps)
    clip_fraction = masked_mean(clipped.astype(jnp.float32), mask)
    info = LossInfo(
        policy_loss=policy_loss,
        value_loss=value_loss,
        entropy=mean_entropy,
        approx_kl=approx_kl,
        clip_fraction=clip_fraction,
        reverse_kl=jax.lax.stop_gradient(reverse_kl),
    )
    return total, info


# ------------------------------------------------------------------------------------------ optimiser
def make_optimizer(
    lr: optax.ScalarOrSchedule, max_grad_norm: float, eps: float = 1e-5
) -> optax.GradientTransformation:
    """Adam after global-norm gradient clipping (the MAPPO reference: eps 1e-5, norm 10).

    Use one per network (the reference keeps separate actor and critic optimisers). ``lr`` may be an optax
    schedule for annealing.
    """
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.adam(lr, eps=eps))


# ------------------------------------------------------------------------------------------ chunking
def _check_chunk_len(time_len: int, chunk_len: int) -> int:
    if chunk_len <= 0:
        raise ValueError(f"chunk_len must be positive, got {chunk_len}")
    if time_len % chunk_len != 0:
        raise ValueError(
            f"rollout length T={time_len} is not a multiple of chunk_len={chunk_len}: a chunk would cross "
            f"the rollout boundary into an unrelated sequence (the MAPPO reference does this). Choose "
            f"chunk_len among the divisors of {time_len}, or a rollout length that {chunk_len} divides."
        )
    return time_len // chunk_len


def _time_len(tree: PyTree) -> int:
    lengths = {leaf.shape[0] for leaf in jax.tree_util.tree_leaves(tree)}
    if len(lengths) != 1:
        raise ValueError(
            f"every leaf needs the same leading time axis, got lengths {sorted(lengths)}"
        )
    return lengths.pop()


def chunk_sequences(tree: PyTree, chunk_len: int) -> PyTree:
    """Cuts time-major rollout data into training chunks that never cross the rollout boundary.

    Each leaf ``(T, B, ...)`` becomes ``(T // L, L, B, ...)`` and then ``(L, (T // L) * B, ...)``: chunk
    ``c`` of sequence ``b`` sits at column ``c * B + b``, matching :func:`chunk_start_carries`. Chunk the
    ``resets`` along with the data so that episode starts inside a chunk still reset the hidden state.

    Args:
        tree: a pytree of arrays with a shared leading time axis ``T`` and batch axis ``B``.
        chunk_len: ``L``, the number of steps each chunk backpropagates through.

    Returns:
        The same pytree with leaves ``(L, (T // L) * B, ...)``.

    Raises:
        ValueError: if ``T`` is not a multiple of ``chunk_len`` (or ``chunk_len <= 0``).
    """
    num_chunks = _check_chunk_len(_time_len(tree), chunk_len)

    def cut(x: Array) -> Array:
        x = x.reshape((num_chunks, chunk_len, *x.shape[1:]))  # (C, L, B, ...)
        x = jnp.swapaxes(x, 0, 1)  # (L, C, B, ...)
        return x.reshape((chunk_len, num_chunks * x.shape[2], *x.shape[3:]))  # (L, C*B, ...)

    return jax.tree_util.tree_map(cut, tree)


def unchunk_sequences(tree: PyTree, num_chunks: int) -> PyTree:
    """Inverse of :func:`chunk_sequences`: leaves ``(L, C * B, ...) -> (C * L, B, ...)``."""

    def join(x: Array) -> Array:
        chunk_len, cols = x.shape[0], x.shape[1]
        if cols % num_chunks != 0:
            raise ValueError(f"{cols} columns do not split into {num_chunks} chunks")
        x = x.reshape((chunk_len, num_chunks, cols // num_chunks, *x.shape[2:]))  # (L, C, B, ...)
        x = jnp.swapaxes(x, 0, 1)  # (C, L, B, ...)
        return x.reshape((num_chunks * chunk_len, *x.shape[2:]))  # (T, B, ...)

    return jax.tree_util.tree_map(join, tree)


def chunk_start_carries(hiddens: PyTree, chunk_len: int) -> PyTree:
    """The hidden state each chunk of :func:`chunk_sequences` starts from.

    Args:
        hiddens: pytree of per-step carries ``(T, B, H)``, where ``hiddens[t]`` is the carry that was passed
            into the network's ``step`` at ``t`` (before the reset at ``t``, which the network applies
            itself from the chunked ``resets``).
        chunk_len: ``L``, as given to :func:`chunk_sequences`.

    Returns:
        Pytree of ``((T // L) * B, H)`` carries, column ``c * B + b`` being ``hiddens[c * L, b]``.

    Raises:
        ValueError: if ``T`` is not a multiple of ``chunk_len``.
    """
    num_chunks = _check_chunk_len(_time_len(hiddens), chunk_len)

    def starts(h: Array) -> Array:
        h = h[::chunk_len]  # (C, B, H)
        return h.reshape((num_chunks * h.shape[1], *h.shape[2:]))  # (C*B, H)

    return jax.tree_util.tree_map(starts, hiddens)
