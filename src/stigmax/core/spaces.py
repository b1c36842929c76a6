"""Per-agent action and observation spaces.

Spaces describe **one agent**; every agent of a scenario shares them, and arrays carry agents on the
leading axis. They sample with an explicit key so scripted random policies stay pure, and convert to
Gymnasium spaces at the adapter boundary (:meth:`Space.to_gymnasium`).
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np


class Space:
    """A set of per-agent values."""

    shape: tuple[int, ...]
    dtype: jnp.dtype

    def sample(self, key: jax.Array, num_agents: int) -> jax.Array:
        """Draws one value per agent: shape ``(num_agents, *self.shape)``."""
        raise NotImplementedError

    def contains(self, x: jax.Array) -> jax.Array:
        """Whether every row of ``x`` (agents on axis 0) lies in the space."""
        raise NotImplementedError

    def to_gymnasium(self) -> gymnasium.Space:
        """The equivalent Gymnasium space (numpy, for adapters)."""
        raise NotImplementedError


@dataclass(frozen=True)
class Box(Space):
    """A box of reals with per-feature bounds."""

    low: float | tuple[float, ...]
    high: float | tuple[float, ...]
    shape: tuple[int, ...]
    dtype: jnp.dtype = jnp.float32

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        low = np.broadcast_to(np.asarray(self.low, np.float32), self.shape)
        high = np.broadcast_to(np.asarray(self.high, np.float32), self.shape)
        return low, high

    def sample(self, key: jax.Array, num_agents: int) -> jax.Array:
        low, high = self._bounds()
        low = np.where(np.isfinite(low), low, -1.0)
        high = np.where(np.isfinite(high), high, 1.0)
        return jax.random.uniform(
            key, (num_agents, *self.shape), self.dtype, jnp.asarray(low), jnp.asarray(high)
        )

    def contains(self, x: jax.Array) -> jax.Array:
        low, high = self._bounds()
        return jnp.all((x >= low) & (x <= high))

    def to_gymnasium(self) -> gymnasium.Space:
        low, high = self._bounds()
        return gymnasium.spaces.Box(low=low.copy(), high=high.copy(), dtype=np.float32)


@dataclass(frozen=True)
class Discrete(Space):
    """One choice among ``n``."""

    n: int
    shape: tuple[int, ...] = ()
    dtype: jnp.dtype = jnp.int32

    def sample(self, key: jax.Array, num_agents: int) -> jax.Array:
        return jax.random.randint(key, (num_agents,), 0, self.n, self.dtype)

    def contains(self, x: jax.Array) -> jax.Array:
        return jnp.all((x >= 0) & (x < self.n))

    def to_gymnasium(self) -> gymnasium.Space:
        return gymnasium.spaces.Discrete(self.n)


@dataclass(frozen=True)
class MultiDiscrete(Space):
    """Several independent choices, choice ``i`` among ``nvec[i]``."""

    nvec: tuple[int, ...]
    dtype: jnp.dtype = jnp.int32

    @property
    def shape(self) -> tuple[int, ...]:  # type: ignore[override]
        return (len(self.nvec),)

    def sample(self, key: jax.Array, num_agents: int) -> jax.Array:
        keys = jax.random.split(key, len(self.nvec))
        cols = [
            jax.random.randint(k, (num_agents,), 0, n, self.dtype)
            for k, n in zip(keys, self.nvec, strict=True)
        ]
        return jnp.stack(cols, axis=-1)

    def contains(self, x: jax.Array) -> jax.Array:
        nvec = jnp.asarray(self.nvec)
        return jnp.all((x >= 0) & (x < nvec))

    def to_gymnasium(self) -> gymnasium.Space:
        return gymnasium.spaces.MultiDiscrete(np.asarray(self.nvec, np.int64))
