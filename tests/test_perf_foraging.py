"""The foraging fast paths agree exactly with the straightforward versions they replace."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import stigmax
from stigmax.core.spatial import neighbours_within
from stigmax.scenarios.foraging import dynamics
from stigmax.scenarios.foraging.observation import first_argmin
from stigmax.scenarios.foraging.types import CARRIED, DELIVERED, ON_GROUND


def test_first_argmin_matches_argmin_with_ties_and_empty_rows() -> None:
    rng = np.random.default_rng(0)
    x = rng.integers(0, 4, size=(50, 7)).astype(np.float32)  # many ties
    x[3] = np.inf  # a row with nothing: argmin gives 0
    x[5, :] = x[5, 0]
    x = jnp.asarray(x)
    np.testing.assert_array_equal(first_argmin(x), jnp.argmin(x, axis=1))
    np.testing.assert_array_equal(first_argmin(x, jnp.min(x, axis=1)), jnp.argmin(x, axis=1))


def test_one_nearest_neighbour_matches_top_k_column() -> None:
    key = jax.random.key(1)
    pos = jnp.round(jax.random.uniform(key, (40, 2), maxval=6.0) * 4) / 4  # ties in distance
    alive = jnp.arange(40) % 7 != 3
    kw = {"world_size": (6.0, 6.0)}
    for method in ("allpairs", "grid"):
        one = neighbours_within(pos, alive, 1.0, 1, method=method, **kw)
        two = neighbours_within(pos, alive, 1.0, 2, method=method, **kw)  # the top_k path
        np.testing.assert_array_equal(one.idx[:, 0], two.idx[:, 0])
        np.testing.assert_array_equal(one.valid[:, 0], two.valid[:, 0])
        np.testing.assert_array_equal(one.dist[:, 0], two.dist[:, 0])
        np.testing.assert_array_equal(one.count, two.count)


def _pickups_reference(
    state: Any, pos: jax.Array, now_alive: jax.Array, params: Any
) -> tuple[jax.Array, jax.Array]:
    """The pickup claim of ``move_items`` with argmin / argmax, as it was first written."""
    num_items = state.items.shape[0]
    d2 = (pos[:, 0, None] - state.items[None, :, 0]) ** 2 + (
        pos[:, 1, None] - state.items[None, :, 1]
    ) ** 2
    on_ground = state.item_status == ON_GROUND
    carrying = state.carried >= 0
    reach = (d2 <= params.pickup_radius**2) & on_ground[None] & (now_alive & ~carrying)[:, None]
    want = jnp.argmin(jnp.where(reach, d2, jnp.inf), axis=1)
    has_want = jnp.any(reach, axis=1)
    claim = has_want[:, None] & (want[:, None] == jnp.arange(num_items)[None])
    winner = jnp.argmax(claim, axis=0)
    return has_want & (winner[want] == jnp.arange(pos.shape[0])), want


def test_move_items_pickups_match_argmin_argmax_reference() -> None:
    env = stigmax.make("foraging-v0", num_agents=24, pickup_radius=1.5)
    params = env.default_params
    _, state = env.reset(jax.random.key(2))
    # Crowd agents onto the food, several per item, some carrying, some items gone.
    items = state.items
    pos = items[jnp.arange(24) % 5] + 0.1 * jax.random.normal(jax.random.key(3), (24, 2))
    status = state.item_status.at[1].set(CARRIED).at[2].set(DELIVERED)
    carried = jnp.where(jnp.arange(24) == 7, 1, -1)
    state = state.replace(pos=pos, item_status=status, carried=carried)
    alive = jnp.arange(24) != 4
    step = dynamics.move_items(state, pos, alive, jnp.zeros(24, bool), params)
    picked, want = _pickups_reference(state, pos, alive, params)
    assert bool(jnp.any(picked)) and int(jnp.sum(picked)) < int(jnp.sum(alive))
    np.testing.assert_array_equal(step.picked, picked)
    np.testing.assert_array_equal(jnp.where(picked, step.carried, -1), jnp.where(picked, want, -1))
