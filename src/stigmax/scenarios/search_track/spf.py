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


def spf_field(maps: Array, params: SearchTrackParams, radius: int) -> Array:
    """Φ ``(N, H, W)`` of drones' merged maps ``(N, 4, H, W)``.

    Both correlations go through the FFT on a grid padded to ``H + 2·radius``, so the circular
    convolution equals the zero-padded linear one (the kernels are symmetric: convolution equals
    correlation); the kernels' transforms are computed once under ``vmap`` with shared params.
    """
    h, w = maps.shape[-2:]
    size = (h + 2 * radius, w + 2 * radius)
    kf = jnp.fft.rfft2(spf_kernels(params, radius), s=size)  # (2, Ph, Pw // 2 + 1)
    x = jnp.stack([maps[:, TARGETS], maps[:, ALLIES]], axis=1)  # (N, 2, H, W)
    y = jnp.fft.irfft2(jnp.fft.rfft2(x, s=size) * kf, s=size)[
        ..., radius : radius + h, radius : radius + w
    ]
    phi = params.spf_searched_weight * maps[:, SEARCHED_TARGETS] - y[:, 0] + y[:, 1]
    return jnp.tanh(phi).astype(jnp.float32)


def drone_field(maps: Array, params: SearchTrackParams, radius: int, use_spf: bool) -> Array:
    """Φ of the drones ``(N, H, W)`` from all nodes' maps ``(N + 1, 4, H, W)``; zeros without SPF."""
    n, g = maps.shape[0] - 1, maps.shape[-1]
    if not use_spf:
        return jnp.zeros((n, g, g), jnp.float32)
    return spf_field(maps[:n], params, radius)
