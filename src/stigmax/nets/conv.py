"""The convolutional torso for grid observations (``encoder='cnn'``), with a loop-friendly conv and pool.

XLA:CPU runs ``lax.conv``'s weight gradient and max-pool's select-and-scatter ~15x slower inside the PPO
update loops (jax#12868), so :func:`conv2d_same` carries a custom VJP and :func:`max_pool_2x2` is a reshape.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from stigmax.nets.layers import (
    MLP,
    activation_by_name,
    kernel_initializer,
)

Array = jax.Array
Initializer = Callable[..., Array]


ENCODERS = ("mlp", "cnn", "gcn")
"""The trunk encoders an :class:`Actor` / :class:`Critic` can use (``encoder``)."""
DEFAULT_CNN_CHANNELS = (16, 32, 32)
"""Default output channels of the three convolution stages of :class:`ConvEncoder`."""


def _three_sizes(values: Sequence[int], owner: str, field: str, form: str, why: str) -> tuple:
    """``values`` as a tuple of three positive ints, or a ValueError naming ``owner``, ``field``,
    the expected ``form`` and ``why`` (where the sizes come from, what needs them)."""
    sizes = tuple(int(s) for s in values)
    if len(sizes) != 3 or any(s < 1 for s in sizes):
        raise ValueError(
            f"{owner}: '{field}' = {tuple(values)!r} must be {form}, three positive sizes {why}"
        )
    return sizes


def _check_chw(obs_shape: Sequence[int], owner: str) -> tuple[int, int, int]:
    """``obs_shape`` as a validated ``(C, H, W)`` tuple of positive ints.

    Raises:
        ValueError: naming ``owner`` and ``obs_shape`` when it is not three positive sizes.
    """
    why = "(the env's obs_shape_chw or state_shape_chw), as encoder 'cnn' needs"
    return _three_sizes(obs_shape, owner, "obs_shape", "(C, H, W)", why)  # type: ignore[return-value]


# Why not nn.Conv and nn.max_pool: inside a ``lax.scan`` or ``while`` loop (PPO's epoch and update
# loops), XLA:CPU runs the weight-gradient convolution of ``lax.conv`` and the select-and-scatter of
# ``max_pool``'s gradient on a slow path (jax-ml/jax#12868): a 3-stage 32 x 32 encoder's gradient on
# 128 rows took 1,100 ms per loop iteration against 78 ms outside a loop. The VJP below computes the
# input gradient as a forward convolution and the weight gradient as one im2col matmul, and the
# pooling is a reshape and max. benchmarks/bench_grid_cnn.py (2-core Xeon, 2,048 rows, channels
# 16-32-32 on 32 x 32, in a scan): 72.5 s per gradient with nn.Conv + nn.max_pool, 1.08 s with these.
_NHWC = ("NHWC", "HWIO", "NHWC")


def _same_padding(kh: int, kw: int) -> list[tuple[int, int]]:
    return [((kh - 1) // 2, kh // 2), ((kw - 1) // 2, kw // 2)]


@jax.custom_vjp
def conv2d_same(x: Array, kernel: Array) -> Array:
    """Stride-1 SAME 2-D correlation ``x (N, H, W, C) ⊛ kernel (kh, kw, C, O) -> (N, H, W, O)``.

    Equal to ``lax.conv_general_dilated(..., "SAME")`` (and ``nn.Conv``), with a VJP that stays
    fast inside loops on the CPU (see above).
    """
    kh, kw = kernel.shape[:2]
    return jax.lax.conv_general_dilated(
        x, kernel, (1, 1), _same_padding(kh, kw), dimension_numbers=_NHWC
    )


def _conv2d_same_fwd(x: Array, kernel: Array) -> tuple[Array, tuple[Array, Array]]:
    return conv2d_same(x, kernel), (x, kernel)


def _conv2d_same_bwd(res: tuple[Array, Array], g: Array) -> tuple[Array, Array]:
    x, kernel = res
    kh, kw = kernel.shape[:2]
    (top, _), (left, _) = _same_padding(kh, kw)
    # d/dx: the output gradient correlated with the flipped kernel, input and output swapped.
    flipped = jnp.flip(kernel, (0, 1)).transpose(0, 1, 3, 2)
    pad = [(kh - 1 - top, top), (kw - 1 - left, left)]
    dx = jax.lax.conv_general_dilated(g, flipped, (1, 1), pad, dimension_numbers=_NHWC)
    # d/dkernel = im2col(x)ᵀ g: the kh·kw shifted copies of the padded input side by side, one matmul.
    _, h, w, c = x.shape
    xp = jnp.pad(x, ((0, 0), (top, kh - 1 - top), (left, kw - 1 - left), (0, 0)))
    cols = jnp.concatenate(
        [xp[:, i : i + h, j : j + w] for i in range(kh) for j in range(kw)], axis=-1
    )  # (N, H, W, kh·kw·C), tap-major like the kernel's (kh, kw, C) layout
    dk = cols.reshape(-1, kh * kw * c).T @ g.reshape(-1, g.shape[-1])
    return dx, dk.reshape(kernel.shape).astype(kernel.dtype)


conv2d_same.defvjp(_conv2d_same_fwd, _conv2d_same_bwd)


def max_pool_2x2(x: Array) -> Array:
    """2 × 2 max-pooling with stride 2 of ``(N, H, W, C)``, SAME (odd sizes padded at the end with
    −inf, as ``nn.max_pool(x, (2, 2), (2, 2), "SAME")``), by a reshape and a max."""
    n, h, w, c = x.shape
    x = jnp.pad(x, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)), constant_values=-jnp.inf)
    return x.reshape(n, (h + 1) // 2, 2, (w + 1) // 2, 2, c).max(axis=(2, 4))


class Conv3x3(nn.Module):
    """A 3 × 3 SAME convolution with bias, parameters named and shaped as ``nn.Conv``'s
    (``kernel (3, 3, C, O)``, ``bias (O,)``), computed by :func:`conv2d_same`."""

    features: int
    kernel_init: nn.initializers.Initializer = nn.initializers.lecun_normal()

    @nn.compact
    def __call__(self, x: Array) -> Array:
        kernel = self.param("kernel", self.kernel_init, (3, 3, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        return conv2d_same(x, kernel) + bias


class ConvEncoder(nn.Module):
    """Convolution stages over a channel-major grid observation, then Dense blocks.

    The IPPO networks of the search-and-track study (``shared/seeds/002_*``) use three stages of
    convolution, max-pooling and ReLU, then two hidden layers: convolutions keep the spatial layout of
    the grid maps that an MLP would have to relearn from a flat vector. Each stage here is
    ``Conv(c, 3x3, SAME) → max_pool(2x2, stride 2, SAME) → activation``; the SAME pooling rounds the
    grid up (8 → 4 → 2 → 1), so grids down to 1x1 pass all three stages. The Dense part is an
    :class:`MLP` without input LayerNorm (the convolutions see the raw [0, 1] maps), with LayerNorm
    after each block when ``layer_norm`` (the stigmax trunk convention; the paper has none).

    Observations come flattened channel-major (``C*H*W``, as ``env.obs_shape_chw`` documents) and flax
    convolutions are NHWC, so the input is reshaped to ``(C, H, W)`` and transposed to ``(H, W, C)``.

    Attributes:
        obs_shape: ``(C, H, W)`` of one flattened input row.
        channels: output channels of each convolution stage (three by default; any number >= 1).
        hidden: widths of the Dense blocks after the flattened convolution output.
        activation: activation name after each pooling and each Dense layer; sets the init gain.
        layer_norm: LayerNorm after each Dense block.
        kernel_init: ``orthogonal`` or ``uniform`` (:func:`kernel_initializer`), convs and Dense alike.
    """

    obs_shape: Sequence[int]
    channels: Sequence[int] = DEFAULT_CNN_CHANNELS
    hidden: Sequence[int] = (64, 64)
    activation: str = "relu"
    layer_norm: bool = True
    kernel_init: str = "orthogonal"

    @nn.compact
    def __call__(self, x: Array) -> Array:
        """``x (..., C*H*W) -> (..., hidden[-1])``; any leading axes (e.g. ``(T, B)``).

        Raises:
            ValueError: if ``obs_shape`` is not ``(C, H, W)``, ``channels`` is empty or not positive,
                or ``x``'s last axis is not ``C*H*W``.
        """
        c, h, w = _check_chw(self.obs_shape, "ConvEncoder")
        channels = tuple(int(k) for k in self.channels)
        if not channels or any(k < 1 for k in channels):
            raise ValueError(
                f"ConvEncoder: 'channels' = {tuple(self.channels)!r} must be one or more positive "
                f"channel counts, e.g. {DEFAULT_CNN_CHANNELS}"
            )
        if x.shape[-1] != c * h * w:
            raise ValueError(
                f"ConvEncoder: input has {x.shape[-1]} features but obs_shape {(c, h, w)} "
                f"needs C*H*W = {c * h * w}"
            )
        act, gain = activation_by_name(self.activation)
        lead = x.shape[:-1]
        # Channel-major rows → NHWC images; leading axes folded into one batch axis for conv/pool.
        y = jnp.transpose(x.reshape((-1, c, h, w)), (0, 2, 3, 1))  # (N, H, W, C)
        for i, feats in enumerate(channels):
            y = Conv3x3(
                feats, kernel_init=kernel_initializer(self.kernel_init, gain), name=f"conv_{i}"
            )(y)
            y = act(max_pool_2x2(y))
        y = y.reshape((y.shape[0], -1))  # (N, h' * w' * channels[-1]), NHWC order
        y = MLP(
            tuple(self.hidden),
            activation=self.activation,
            layer_norm=self.layer_norm,
            input_norm=False,
            kernel_init=self.kernel_init,
            name="mlp",
        )(y)
        return y.reshape((*lead, y.shape[-1]))
