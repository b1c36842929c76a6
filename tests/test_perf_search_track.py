"""The fast paths of ``search-track-v0`` against their straightforward versions (tiny sizes)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stigmax.core import comms
from stigmax.scenarios.search_track.env import SearchTrackEnv
from stigmax.scenarios.search_track.knowledge import (
    discs,
    one_hot_cells,
    pair_within,
    sense,
)


@pytest.mark.parametrize("n", [1, 5, 40])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.int32, jnp.bool_])
def test_max_merge_by_sender_equals_max_merge(n: int, dtype: jnp.dtype) -> None:
    k1, k2, k3 = jax.random.split(jax.random.key(n), 3)
    received = jax.random.uniform(k1, (n, n)) < 0.4
    if dtype == jnp.bool_:
        maps = jax.random.uniform(k2, (n, 3, 4)) < 0.3
        payload = jax.random.uniform(k3, (n, 3, 4)) < 0.3
    else:
        maps = (jax.random.normal(k2, (n, 3, 4)) * 100).astype(dtype)
        payload = (jax.random.normal(k3, (n, 3, 4)) * 100).astype(dtype)
    for pay in (None, payload):
        want = comms.max_merge(maps, received, pay)
        got = jax.jit(comms.max_merge_by_sender)(maps, received, pay)
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def _sense_reference(pos, alive, targets, params, g):
    """The marks as any(hit & one-hot cell) per cell: the formulation the scatter replaced."""
    n = pos.shape[0]
    disc_t = discs(pos, params.target_sensor_radius, g, g) & alive[:, None, None]
    disc_a = discs(pos, params.ally_sensor_radius, g, g) & alive[:, None, None]
    seen_t = pair_within(pos, targets, params.target_sensor_radius) & alive[:, None]
    seen_a = (
        pair_within(pos, pos, params.ally_sensor_radius)
        & alive[:, None]
        & alive[None, :]
        & ~jnp.eye(n, dtype=bool)
    )
    mark_t = jnp.any(seen_t[:, :, None, None] & one_hot_cells(targets, g, g)[None], axis=1)
    mark_a = jnp.any(seen_a[:, :, None, None] & one_hot_cells(pos, g, g)[None], axis=1)
    marks = jnp.stack([disc_t, mark_t, disc_a, mark_a], axis=1).astype(jnp.float32)
    return jnp.concatenate([marks, jnp.zeros((1, 4, g, g), jnp.float32)]), seen_t, disc_t


@pytest.mark.parametrize("seed", range(4))
def test_sense_scatter_equals_one_hot_reference(seed: int) -> None:
    g, n, t = 12, 5, 4
    env = SearchTrackEnv(grid_size=g, num_agents=n, num_targets=t)
    params = env.default_params
    k1, k2, k3 = jax.random.split(jax.random.key(seed), 3)
    # Few cells, so drones share cells with each other and with targets.
    pos = jax.random.randint(k1, (n, 2), 0, 4)
    targets = jax.random.randint(k2, (t, 2), 0, 4)
    alive = jax.random.uniform(k3, (n,)) < 0.7
    got = jax.jit(sense, static_argnums=4)(pos, alive, targets, params, g)
    want = _sense_reference(pos, alive, targets, params, g)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_zero_latency_shortcut_equals_delay_line() -> None:
    """``max_latency = 0`` skips reading the delay line; a longer line at latency 0 reads it."""
    envs = [SearchTrackEnv(grid_size=10, num_agents=3, max_latency=m) for m in (0, 2)]
    params = envs[0].default_params.replace(max_steps=15, message_loss=0.2)
    runs = []
    for env in envs:
        key = jax.random.key(3)
        obs, state = env.reset(key, params)
        step = jax.jit(env.step)
        out = [obs]
        for i in range(30):
            actions = jax.random.randint(jax.random.fold_in(key, i), (3,), 0, 5)
            obs, state, reward, *_ = step(jax.random.fold_in(key, 100 + i), state, actions, params)
            out += [obs, reward, state.maps, state.stamps, state.bytes]
        runs.append(out)
    for a, b in zip(*runs, strict=True):
        # Knowledge exactly; the observation and reward carry the SPF, whose FFT rounds
        # differently in the two compiled programs (~1e-7).
        if a.dtype == jnp.float32 and a.ndim <= 2:
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-6)
        else:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _spf_direct(maps: np.ndarray, kernels: np.ndarray, w_s: float) -> np.ndarray:
    """Φ by a float64 zero-padded correlation, cell by cell (the FFT's slow reference)."""
    n, _, h, w = maps.shape
    r = kernels.shape[-1] // 2
    pad = np.pad(maps.astype(np.float64), ((0, 0), (0, 0), (r, r), (r, r)))
    out = np.zeros((n, h, w))
    for y in range(h):
        for x in range(w):
            win = pad[:, :, y : y + 2 * r + 1, x : x + 2 * r + 1]
            t = np.sum(win[:, 1] * kernels[0], axis=(1, 2))
            a = np.sum(win[:, 3] * kernels[1], axis=(1, 2))
            out[:, y, x] = w_s * maps[:, 0, y, x] - t + a
    return np.tanh(out)


@pytest.mark.parametrize(("g", "radius"), [(4, 10), (9, 3), (16, 10)])
def test_spf_field_one_fft_round_equals_direct_correlation(g: int, radius: int) -> None:
    from stigmax.scenarios.search_track.spf import spf_field, spf_kernels

    env = SearchTrackEnv(grid_size=g)
    params = env.default_params.replace(
        spf_target_radius=min(3.0, radius), spf_overlap_radius=2.0, comm_radius=float(radius)
    )
    maps = np.asarray(jax.random.uniform(jax.random.key(g), (3, 4, g, g))) ** 4
    got = jax.jit(spf_field, static_argnums=2)(jnp.asarray(maps), params, radius)
    kernels = np.asarray(spf_kernels(params, radius), np.float64)
    want = _spf_direct(maps, kernels, float(params.spf_searched_weight))
    np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=5e-6)
