"""Behaviour of foraging-v0: pickups, deliveries, pheromone, collisions, loss, rewards, metrics.

Situations are built by editing a reset state; one jitted step (params traced) serves every test.
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stigmax
from stigmax.evaluation.rollout import make_evaluate
from stigmax.policies import make_policy
from stigmax.scenarios.foraging import env as F

N = 4
ENV = stigmax.make(
    "foraging-v0", num_agents=N, num_circle_obstacles=0, num_rect_obstacles=0, max_steps=50
)
QUIET = ENV.replace_params(shaping=False, evaporation=0.0, diffusion=0.0)
STEP = jax.jit(ENV._masked_step)
ROTATE = 3  # rotate left in place: the agent stays where it is


@pytest.fixture(scope="module")
def base_state() -> F.ForagingState:
    _, state = jax.jit(ENV.reset)(jax.random.key(0), QUIET)
    return state


def actions(move: int = ROTATE, deposit: int = 0) -> jax.Array:
    return jnp.tile(jnp.array([[move, deposit]], jnp.int32), (N, 1))


def spread(state: F.ForagingState) -> F.ForagingState:
    """Agents far apart, far from food and nest, pheromone empty."""
    pos = jnp.array([[2.0, 2.0], [2.0, 18.0], [18.0, 2.0], [18.0, 18.0]])
    return state.replace(pos=pos, odo_pos=pos, pheromone=jnp.zeros_like(state.pheromone))


def test_observation_table_matches_features() -> None:
    assert F.NUM_OBS == 23 == len(F.OBS_FEATURES)
    assert ENV.observation_space().shape == (23,)
    doc = F.ForagingEnv.__doc__
    for i, name in enumerate(F.OBS_FEATURES):
        assert re.search(rf"^\s+{i}\s+{name}\b", doc, re.M), f"feature {i} missing from the spec"


def test_pickup_then_delivery(base_state: F.ForagingState) -> None:
    state = spread(base_state)
    item = state.items[0]
    state = state.replace(
        pos=state.pos.at[0].set(item + 0.1), odo_pos=state.odo_pos.at[0].set(item + 0.1)
    )
    _, state, reward, *_, info = STEP(jax.random.key(1), state, actions(), QUIET)
    assert int(state.carried[0]) == 0 and int(state.item_status[0]) == F.CARRIED
    assert float(reward[0]) == pytest.approx(6.0)
    assert np.all(np.asarray(reward[1:]) == 0.0)
    assert float(info["metrics"]["pickups"]) == 1.0
    # The carried item travels with its carrier; bring it into the nest.
    state = state.replace(
        pos=state.pos.at[0].set(state.nest), odo_pos=state.odo_pos.at[0].set(state.nest)
    )
    _, state, reward, *_, info = STEP(jax.random.key(2), state, actions(), QUIET)
    assert int(state.item_status[0]) == F.DELIVERED and int(state.carried[0]) == -1
    assert float(reward[0]) == pytest.approx(30.0)
    assert float(info["metrics"]["food_delivered"]) == 1.0
    assert float(info["metrics"]["deliveries_per_pickup"]) == 1.0


def test_contested_item_goes_to_lowest_index(base_state: F.ForagingState) -> None:
    state = spread(base_state)
    item = state.items[0]
    pos = (
        state.pos.at[1].set(item + jnp.array([0.22, 0.0])).at[2].set(item - jnp.array([0.22, 0.0]))
    )
    # Keep every other item out of reach.
    items = state.items.at[1:].set(jnp.array([10.0, 10.0]))
    state = state.replace(pos=pos, odo_pos=pos, items=items)
    _, state, _reward, *_ = STEP(jax.random.key(3), state, actions(), QUIET)
    assert int(state.carried[1]) == 0
    assert int(state.carried[2]) == -1


def test_pheromone_deposit_mass_and_switch(base_state: F.ForagingState) -> None:
    state = spread(base_state)
    params = QUIET.replace(evaporation=0.1, diffusion=0.2, deposit_amount=2.0)
    _, new, *_ = STEP(jax.random.key(4), state, actions(deposit=1), params)
    # Diffusion conserves mass; evaporation takes 10 %.
    assert float(jnp.sum(new.pheromone)) == pytest.approx(N * 2.0 * 0.9, rel=1e-5)
    obs, *_ = STEP(jax.random.key(5), new, actions(), params)
    assert float(jnp.max(obs[:, 4])) > 0.0  # the agents smell what they laid
    off = params.replace(pheromone_enabled=False)
    obs, new_off, *_ = STEP(jax.random.key(4), state, actions(deposit=1), off)
    assert float(jnp.abs(new_off.pheromone).sum()) == 0.0
    assert float(jnp.abs(obs[:, 1:5]).sum()) == 0.0


def test_collision_counted_once_per_contact(base_state: F.ForagingState) -> None:
    state = spread(base_state)
    pos = state.pos.at[1].set(state.pos[0] + jnp.array([0.3, 0.0]))  # overlap: 0.3 < 2 * 0.2
    state = state.replace(pos=pos, odo_pos=pos)
    _, state, reward, *_, info = STEP(jax.random.key(6), state, actions(), QUIET)
    assert np.asarray(state.collided)[:2].all() and not np.asarray(state.collided)[2:].any()
    assert np.allclose(np.asarray(reward[:2]), -1.5)
    assert float(info["metrics"]["collisions"]) == 2.0
    gap = float(jnp.linalg.norm(state.pos[0] - state.pos[1]))
    assert gap >= 0.4 - 1e-5  # pushed apart
    # Pushed apart and then touching again would count again; staying apart costs nothing.
    _, state, reward, *_ = STEP(jax.random.key(7), state, actions(), QUIET)
    assert np.allclose(np.asarray(reward), 0.0)


def test_held_item_at_time_limit_is_undelivered(base_state: F.ForagingState) -> None:
    state = spread(base_state)
    state = state.replace(
        carried=state.carried.at[0].set(5),
        item_status=state.item_status.at[5].set(F.CARRIED),
        time=jnp.asarray(QUIET.max_steps - 1, jnp.int32),
    )
    _, _, reward, _terminated, truncated, info = STEP(jax.random.key(8), state, actions(), QUIET)
    assert np.asarray(truncated).all() and bool(info["episode_done"])
    assert float(reward[0]) == pytest.approx(-10.0)
    assert np.allclose(np.asarray(reward[1:]), 0.0)


def test_lost_agent_drops_item_and_goes_dark(base_state: F.ForagingState) -> None:
    state = spread(base_state)
    state = state.replace(
        carried=state.carried.at[0].set(5),
        item_status=state.item_status.at[5].set(F.CARRIED),
        fail_time=state.fail_time.at[0].set(1),
    )
    obs, new, reward, terminated, *_ = STEP(jax.random.key(9), state, actions(move=0), QUIET)
    assert not bool(new.alive[0]) and bool(terminated[0]) and not bool(terminated[1])
    assert int(new.item_status[5]) == F.ON_GROUND
    assert np.allclose(np.asarray(new.items[5]), np.asarray(new.pos[0]))
    assert float(reward[0]) == pytest.approx(-10.0)
    assert float(jnp.abs(obs[0]).sum()) == 0.0
    # Once lost it stays put whatever it is told.
    _, later, reward, *_ = STEP(jax.random.key(10), new, actions(move=0), QUIET)
    assert np.allclose(np.asarray(later.pos[0]), np.asarray(new.pos[0]))
    assert float(reward[0]) == 0.0


def test_shaping_rewards_progress_home(base_state: F.ForagingState) -> None:
    state = spread(base_state)
    # Agent 0 carries and faces the nest from (2, 2).
    to_nest = jnp.arctan2(state.nest[1] - 2.0, state.nest[0] - 2.0)
    state = state.replace(
        carried=state.carried.at[0].set(5),
        item_status=state.item_status.at[5].set(F.CARRIED),
        heading=state.heading.at[0].set(to_nest),
    )
    shaped = QUIET.replace(shaping=True)
    _, _, reward, *_ = STEP(jax.random.key(11), state, actions(move=0), shaped)
    assert float(reward[0]) == pytest.approx(0.5 * float(shaped.speed), rel=1e-3)
    _, _, reward, *_ = STEP(jax.random.key(11), state, actions(move=0), QUIET)
    assert float(reward[0]) == 0.0


def test_coverage_and_global_state(base_state: F.ForagingState) -> None:
    state = spread(base_state)
    _, new, *_, info = STEP(jax.random.key(12), state, actions(move=0), QUIET)
    assert 0.0 < float(info["metrics"]["coverage"]) <= 1.0
    gs = ENV.global_state(new, QUIET)
    big = stigmax.make("foraging-v0", num_agents=9)
    _, big_state = big.reset(jax.random.key(0))
    assert gs.shape[1] == big.global_state(big_state).shape[1]  # same width for any swarm size
    dead = new.replace(alive=new.alive.at[2].set(False))
    assert float(jnp.abs(ENV.global_state(dead, QUIET)[2]).sum()) == 0.0


def test_sensor_noise_changes_only_sensed_features(base_state: F.ForagingState) -> None:
    noisy = QUIET.replace(sensor_noise=0.5)
    obs_clean, *_ = STEP(jax.random.key(13), spread(base_state), actions(), QUIET)
    obs_noisy, *_ = STEP(jax.random.key(13), spread(base_state), actions(), noisy)
    diff = np.abs(np.asarray(obs_noisy - obs_clean))
    assert diff[:, 1:20].mean() > 0.1
    assert diff[:, [0, 20, 21, 22]].max() == 0.0


def test_rule_based_swarm_beats_random() -> None:
    env = stigmax.make("foraging-v0", num_agents=8, max_steps=200)
    got = {}
    for name in ("rules", "random"):
        out = make_evaluate(env, make_policy(name, env), 8)(jax.random.key(0))
        got[name] = np.asarray(out["food_delivered"])
    assert got["rules"].mean() > got["random"].mean() + 3.0, got


def test_evaluate_horizon_shorter_than_episode_reports_progress() -> None:
    env = stigmax.make("foraging-v0", num_agents=4, max_steps=40)
    out = make_evaluate(env, make_policy("random", env), 2, horizon=10)(jax.random.key(0))
    assert np.all(np.asarray(out["length"]) == 10.0)
    assert np.all(np.asarray(out["coverage"]) > 0.0)  # metrics of the unfinished episode, not zeros
    assert np.all(np.asarray(out["alive_agents"]) == 4.0)


def test_obstacle_sizes_follow_params() -> None:
    env = stigmax.make(
        "foraging-v0",
        num_agents=4,
        circle_min_radius=0.3,
        circle_max_radius=0.4,
        rect_min_length=2.0,
        rect_max_length=2.0,
        rect_min_width=0.5,
        rect_max_width=0.5,
    )
    _, state = env.reset(jax.random.key(3))
    r = np.asarray(state.obstacles.circles[:, 2])
    assert np.all((r >= 0.3) & (r <= 0.4))
    rects = np.asarray(state.obstacles.rects)
    sides = np.sort(np.stack([rects[:, 2] - rects[:, 0], rects[:, 3] - rects[:, 1]], 1), axis=1)
    assert np.allclose(sides, [0.5, 2.0], atol=1e-5)
    with pytest.raises(ValueError, match="circle_min_radius"):
        stigmax.make("foraging-v0", circle_min_radius=2.0, circle_max_radius=1.0)
