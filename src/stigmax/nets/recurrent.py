"""The GRU with resets every recurrent actor and critic uses.

# Important: ``resets[t]`` is True when ``xs[t]`` is the *first* observation of an episode (the done of
# the *previous* step); the carry is zeroed *before* the cell reads ``xs[t]``. Store, at every step, the
# carry passed *into* ``step`` (before the reset): a chunk started from it reproduces the rollout.
"""

from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from stigmax.nets.layers import (
    orthogonal,
)

Array = jax.Array
Initializer = Callable[..., Array]


class _ResetGRUCell(nn.Module):
    """One GRU step that first zeroes the carry where ``reset`` is set (see the module docstring)."""

    hidden: int

    @nn.compact
    def __call__(self, carry: Array, inputs: tuple[Array, Array]) -> tuple[Array, Array]:
        x, reset = inputs  # (B, F), (B,) bool
        carry = jnp.where(reset[..., None], jnp.zeros_like(carry), carry)  # (B, H)
        carry, _ = nn.GRUCell(
            features=self.hidden,
            kernel_init=orthogonal(1.0),
            recurrent_kernel_init=orthogonal(1.0),
            bias_init=nn.initializers.zeros,
            name="gru",
        )(carry, x)
        return carry, carry  # the raw hidden state is both the next carry and the output


class ResetGRU(nn.Module):
    """A GRU scanned over time that resets its carry at episode starts; LayerNorm on its output.

    The carry stays the raw GRU state (LayerNorm is applied to the outputs only, as in the MAPPO
    reference), so a stored carry resumes the sequence exactly.

    Attributes:
        hidden: size ``H`` of the hidden state.
        layer_norm: LayerNorm on the outputs.
        unroll: time steps unrolled per loop iteration of the scan; unrolling the (short) training
            chunks lets XLA fuse across steps (about 12% faster backward on CPU at 10-step chunks).
    """

    hidden: int
    layer_norm: bool = True
    unroll: int = 16

    def setup(self) -> None:
        self.cell = _ResetGRUCell(self.hidden)
        self.norm = nn.LayerNorm() if self.layer_norm else (lambda h: h)

    def __call__(self, carry: Array, xs: Array, resets: Array) -> tuple[Array, Array]:
        """Runs the cell over a sequence.

        Args:
            carry: ``(B, H)`` hidden state before ``xs[0]`` (before its reset is applied).
            xs: ``(T, B, F)`` inputs.
            resets: ``(T, B)`` bool, True where ``xs[t]`` starts an episode: the carry is zeroed before
                the cell reads ``xs[t]``.

        Returns:
            ``(carry (B, H), ys (T, B, H))``: the carry after the last step and the normalised outputs.
        """

        def body(cell: _ResetGRUCell, c: Array, inp: tuple[Array, Array]) -> tuple[Array, Array]:
            return cell(c, inp)

        # Lifted scan over the shared submodule: one set of parameters for every step and for `step`.
        scan = nn.scan(
            body, variable_broadcast="params", split_rngs={"params": False}, unroll=self.unroll
        )
        carry, hs = scan(self.cell, carry, (xs, resets))  # (B, H), (T, B, H)
        return carry, self.norm(hs)

    def step(self, carry: Array, x: Array, reset: Array) -> tuple[Array, Array]:
        """One step for acting: ``carry (B, H), x (B, F), reset (B,) -> (carry (B, H), y (B, H))``."""
        carry, h = self.cell(carry, (x, reset))
        return carry, self.norm(h)

    @staticmethod
    def initialize_carry(batch: int, hidden: int) -> Array:
        """Zero hidden state ``(batch, hidden)`` float32, the state a reset restores."""
        return jnp.zeros((batch, hidden), jnp.float32)
