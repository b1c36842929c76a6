"""The stigmergic potential field Φ of ``search-track-v0``: its two kernels and their correlation.

``Φ = tanh(w_s · S − K_t ⊛ T + K_a ⊛ A)`` on a drone's merged maps; the kernels and the FFT
implementation are described in ``docs/scenarios/search_track.md``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stigmax.scenarios.search_track.types import (
    ALLIES,
    SEARCHED_TARGETS,
    TARGETS,
    SearchTrackParams,
)

Array = jax.Array

_EPS = 1e-6


def spf_kernels(params: SearchTrackParams, radius: int) -> Array:
    """The SPF kernels ``(2, K, K)``, K = 2·radius + 1: the target cone ``K_t`` and the ally kernel
    ``K_a`` (repulsive peak inside ``D``, attractive ring between ``D`` and ``comm_radius``)."""
    off = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    d = jnp.sqrt(off[:, None] ** 2 + off[None, :] ** 2)
    k_t = params.spf_target_weight * jnp.maximum(0.0, 1.0 - d / params.spf_target_radius)
    big_d, r_c = params.spf_overlap_radius, params.comm_radius
    mid = 0.5 * (big_d + r_c)
    half = jnp.maximum(0.5 * (r_c - big_d), _EPS)
    repel = jnp.where(d < big_d, params.spf_overlap_weight * (1.0 - d / big_d), 0.0)
    ring = (d >= big_d) & (d <= r_c)
    well = jnp.where(
        ring, -params.spf_link_weight * jnp.maximum(0.0, 1.0 - jnp.abs(d - mid) / half), 0.0
    )
    return jnp.stack([k_t, repel + well]).astype(jnp.float32)


def _fft_size(n: int, radius: int) -> int:
    """The smallest 2·3·5·7-smooth length ``>= max(n + radius, 2·radius + 1)``.

    ``n + radius`` is enough for a circular convolution to equal the zero-padded linear one on
    the ``n`` output cells (what wraps around lands on the ``radius`` zero cells past the grid),
    and ``2·radius + 1`` holds the kernel; smooth lengths are the FFT's fast ones.
    """
    size = max(n + radius, 2 * radius + 1)
    while True:
        m = size
        for f in (2, 3, 5, 7):
            while m % f == 0:
                m //= f
        if m == 1:
            return size
        size += 1


def spf_field(maps: Array, params: SearchTrackParams, radius: int) -> Array:
    """Φ ``(N, H, W)`` of drones' merged maps ``(N, 4, H, W)``.

    Both correlations go through one FFT round: the two channels' transforms are weighted by the
    kernels' (computed once under ``vmap`` with shared params) and summed, so one inverse
    transform gives ``K_a ⊛ A − K_t ⊛ T``. The grid is padded to :func:`_fft_size` with the
    kernels centred on cell 0, so the circular convolution equals the zero-padded linear one
    on the grid (the kernels are symmetric: convolution equals correlation).
    """
    h, w = maps.shape[-2:]
    size = (_fft_size(h, radius), _fft_size(w, radius))
    kernels = spf_kernels(params, radius)  # (2, K, K), centre at [radius, radius]
    k = kernels.shape[-1]
    kernels = jnp.pad(kernels, ((0, 0), (0, size[0] - k), (0, size[1] - k)))
    kernels = jnp.roll(kernels, (-radius, -radius), axis=(1, 2))
    sign = jnp.asarray([-1.0, 1.0], jnp.float32)[:, None, None]
    kf = jnp.fft.rfft2(kernels * sign)  # (2, Ph, Pw // 2 + 1): −K_t, +K_a
    x = jnp.stack([maps[:, TARGETS], maps[:, ALLIES]], axis=1)  # (N, 2, H, W)
    y = jnp.fft.irfft2(jnp.sum(jnp.fft.rfft2(x, s=size) * kf, axis=1), s=size)[..., :h, :w]
    phi = params.spf_searched_weight * maps[:, SEARCHED_TARGETS] + y
    return jnp.tanh(phi).astype(jnp.float32)


def drone_field(maps: Array, params: SearchTrackParams, radius: int, use_spf: bool) -> Array:
    """Φ of the drones ``(N, H, W)`` from all nodes' maps ``(N + 1, 4, H, W)``; zeros without SPF."""
    n, g = maps.shape[0] - 1, maps.shape[-1]
    if not use_spf:
        return jnp.zeros((n, g, g), jnp.float32)
    return spf_field(maps[:n], params, radius)
