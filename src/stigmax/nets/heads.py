"""Action and value heads: (multi-)categorical with masks, diagonal Gaussian, value."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from stigmax.nets.layers import (
    _PAD_LOGIT,
    INVALID_LOGIT,
    POLICY_GAIN,
    VALUE_GAIN,
    orthogonal,
)

Array = jax.Array
Initializer = Callable[..., Array]


@struct.dataclass
class MultiCategorical:
    """Independent categoricals, one per sub-action of a MultiDiscrete space, in one padded array.

    Written here instead of wrapping distrax so that one array holds all sub-actions (one
    ``log_softmax`` for all, any leading axes, a plain pytree that leaves ``jit``), and no dependency
    beyond flax is needed. Sub-actions with fewer choices than the largest are padded with
    impossible logits, so padding is never sampled and adds nothing to the entropy.
    """

    logits: Array  # (..., K, max_n) float32, invalid and padding entries very negative

    @property
    def log_probs(self) -> Array:
        """Normalised log-probabilities ``(..., K, max_n)``."""
        return jax.nn.log_softmax(self.logits, axis=-1)

    def sample(self, key: Array) -> Array:
        """Draws actions ``(..., K)`` int32."""
        return jax.random.categorical(key, self.logits, axis=-1).astype(jnp.int32)

    def log_prob(self, actions: Array) -> Array:
        """Joint log-probability ``(...)`` of ``actions (..., K)``: the sum over sub-actions."""
        picked = jnp.take_along_axis(
            self.log_probs, actions[..., None].astype(jnp.int32), axis=-1
        )  # (..., K, 1)
        return jnp.sum(picked[..., 0], axis=-1)

    def entropy(self) -> Array:
        """Joint entropy ``(...)``: the sum of the sub-actions' entropies (they are independent)."""
        logp = self.log_probs
        # exp(−1e10) is exactly 0, so invalid and padding entries contribute 0 · (−1e10) = 0, not NaN.
        return -jnp.sum(jnp.exp(logp) * logp, axis=(-2, -1))

    def mode(self) -> Array:
        """Most likely actions ``(..., K)`` int32 (greedy evaluation)."""
        return jnp.argmax(self.logits, axis=-1).astype(jnp.int32)


class CategoricalHead(nn.Module):
    """Linear head to a :class:`MultiCategorical` over a MultiDiscrete action space.

    Attributes:
        num_actions: choices per sub-action, ``nvec`` of the space; ``(n,)`` for a Discrete space, whose
            actions then have shape ``(..., 1)``.
    """

    num_actions: Sequence[int]

    @nn.compact
    def __call__(self, x: Array, action_mask: Array | None = None) -> MultiCategorical:
        """Builds the distribution.

        Args:
            x: ``(..., F)`` features.
            action_mask: optional ``(..., sum(num_actions))`` bool, the sub-actions' choices concatenated
                (as a MultiDiscrete mask usually comes); False marks an invalid choice, whose logit
                becomes :data:`INVALID_LOGIT`.

        Returns:
            A :class:`MultiCategorical` with logits ``(..., K, max(num_actions))``.
        """
        nvec = tuple(int(n) for n in self.num_actions)
        flat = nn.Dense(
            sum(nvec), kernel_init=orthogonal(POLICY_GAIN), bias_init=nn.initializers.zeros
        )(x)  # (..., sum(nvec))
        if action_mask is not None:
            flat = jnp.where(action_mask, flat, INVALID_LOGIT)
        width = max(nvec)
        groups, start = [], 0
        for n in nvec:
            part = flat[..., start : start + n]
            pad = [(0, 0)] * (part.ndim - 1) + [(0, width - n)]
            groups.append(jnp.pad(part, pad, constant_values=_PAD_LOGIT))
            start += n
        return MultiCategorical(logits=jnp.stack(groups, axis=-2))  # (..., K, max_n)


LOG_STD_MIN = -5.0
"""Smallest log-std a :class:`GaussianHead` uses (std ≈ 0.0067): keeps log-probs and ratios finite
once the policy has become nearly deterministic."""
LOG_STD_MAX = 2.0
"""Largest log-std a :class:`GaussianHead` uses (std ≈ 7.4): beyond it samples of a [-1, 1] action
are almost all clipped by the env, and exploring further tells the policy nothing."""
LOG_STD_INIT = -0.5
"""Default initial log-std (std ≈ 0.61): explores most of a [-1, 1] action range from the start."""
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


@struct.dataclass
class DiagGaussian:
    """Independent normals, one per action dimension: the continuous counterpart of
    :class:`MultiCategorical`, with the same interface (``sample``, ``log_prob``, ``entropy``, ``mode``).

    Samples are *unbounded*: a trainer clips them to the action space's bounds only on the way to the
    env, and stores and evaluates the log-probability of the unclipped sample (why: see
    :mod:`stigmax.algos.mappo`). ``log_std`` usually has shape ``(D,)`` (state-independent) and
    broadcasts against ``mean``.
    """

    mean: Array  # (..., D) float32
    log_std: Array  # (D,) or (..., D) float32, already clipped to [LOG_STD_MIN, LOG_STD_MAX]

    @property
    def std(self) -> Array:
        """Standard deviations, broadcast to ``mean``'s shape ``(..., D)``."""
        return jnp.broadcast_to(jnp.exp(self.log_std), self.mean.shape)

    def sample(self, key: Array) -> Array:
        """Draws actions ``(..., D)`` float32: ``mean + std * ε``, ``ε ~ N(0, I)``."""
        eps = jax.random.normal(key, self.mean.shape, jnp.float32)
        return self.mean + self.std * eps

    def log_prob(self, actions: Array) -> Array:
        """Joint log-density ``(...)`` of ``actions (..., D)``: the sum over dimensions."""
        z = (actions - self.mean) / self.std
        log_std = jnp.broadcast_to(self.log_std, self.mean.shape)
        return jnp.sum(-0.5 * jnp.square(z) - log_std - _LOG_SQRT_2PI, axis=-1)

    def entropy(self) -> Array:
        """Joint differential entropy ``(...)``: ``Σ_d (½ log(2πe) + log σ_d)``."""
        log_std = jnp.broadcast_to(self.log_std, self.mean.shape)
        return jnp.sum(0.5 + _LOG_SQRT_2PI + log_std, axis=-1)

    def mode(self) -> Array:
        """The mean ``(..., D)`` (greedy evaluation; the caller clips it to the bounds)."""
        return self.mean


class GaussianHead(nn.Module):
    """Linear mean and a learned, state-independent log-std: a :class:`DiagGaussian` over ``R^D``.

    The mean layer gets the categorical head's small gain (:data:`POLICY_GAIN`), so the initial policy
    is centred on 0 for every observation and explores by its std alone. The log-std is one parameter
    per dimension rather than an output of the network, as in PPO's reference continuous-control
    setups: it cannot collapse on a few states, and the entropy bonus acts on it directly. It is
    clipped to ``[log_std_min, log_std_max]`` where it is used (the parameter itself is free).

    Attributes:
        action_dim: ``D``, the number of action dimensions (``prod(shape)`` of the Box).
        log_std_init: initial log-std of every dimension.
        log_std_min: lower clip of the log-std.
        log_std_max: upper clip of the log-std.
    """

    action_dim: int
    log_std_init: float = LOG_STD_INIT
    log_std_min: float = LOG_STD_MIN
    log_std_max: float = LOG_STD_MAX

    @nn.compact
    def __call__(self, x: Array, action_mask: Array | None = None) -> DiagGaussian:
        """``x (..., F) -> DiagGaussian`` with mean ``(..., D)``.

        Raises:
            ValueError: if an ``action_mask`` is given; a continuous action has no choices to mask.
        """
        if action_mask is not None:
            raise ValueError("a continuous (Gaussian) action head takes no action_mask")
        mean = nn.Dense(
            self.action_dim,
            kernel_init=orthogonal(POLICY_GAIN),
            bias_init=nn.initializers.zeros,
        )(x)
        log_std = self.param(
            "log_std", nn.initializers.constant(self.log_std_init), (self.action_dim,), jnp.float32
        )
        return DiagGaussian(
            mean=mean, log_std=jnp.clip(log_std, self.log_std_min, self.log_std_max)
        )


class ValueHead(nn.Module):
    """Linear value head with gain 1: ``(..., F) -> (...)``."""

    @nn.compact
    def __call__(self, x: Array) -> Array:
        v = nn.Dense(1, kernel_init=orthogonal(VALUE_GAIN), bias_init=nn.initializers.zeros)(x)
        return v[..., 0]
