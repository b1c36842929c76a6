"""boxes-v0: the light model, gripping, the big-box two-robot rule, box motion, delivery, tasks."""

from __future__ import annotations

import inspect
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stigmax
from stigmax.core.arena import Obstacles
from stigmax.core.sensors import raycast_circles, raycast_discs
from stigmax.scenarios.boxes.env import DELIVERED, FREE, HELD, LIGHT_ANGLES, OBS, BoxesEnv

pytestmark = pytest.mark.xdist_group("boxes")

N, B = 3, 3


class Compiled:
    """One small env and its jitted step, shared by the tests of one task."""

    def __init__(self, **overrides):
        overrides = {"num_agents": N, "max_boxes": B, **overrides}
        self.env: BoxesEnv = stigmax.make("boxes-v0", **overrides)
        self.params = self.env.default_params
        self.reset = jax.jit(self.env.reset_env)
        self.step = jax.jit(self.env.step_env)


@pytest.fixture(scope="module")
def forage() -> Compiled:
    return Compiled(num_boxes=3, num_big_boxes=1, moving_boxes=True, max_steps=1000)


@pytest.fixture(scope="module")
def transport() -> Compiled:
    return Compiled(task="transport", num_agents=4, num_boxes=3, num_big_boxes=1, max_steps=1000)


def place(c: Compiled, robots, boxes, grip=None, big=None, status=None, key=0):
    """A state with robots at ``(x, y, heading)`` and boxes at ``(x, y)``."""
    _, s = c.reset(jax.random.PRNGKey(key), c.params)
    r = np.asarray(robots, np.float32)
    bx = np.asarray(boxes, np.float32)
    s = s.replace(
        pos=jnp.asarray(r[:, :2]),
        heading=jnp.asarray(r[:, 2]),
        box_pos=jnp.asarray(bx),
        grip=jnp.asarray(grip if grip is not None else [-1] * N, jnp.int32),
        box_big=jnp.asarray(big if big is not None else [False] * B),
        box_status=jnp.asarray(status if status is not None else [FREE] * B, jnp.int32),
    )
    obs = c.env._observe(s, c.params)
    return s.replace(
        last_obs=obs,
        prev_light=obs[:, jnp.array([0, 7])],
        prev_nest=obs[:, OBS["nest_distance"]] * 3,
    )


def run(c: Compiled, s, actions, steps: int, key: int = 0):
    out = None
    for t in range(steps):
        out = c.step(
            jax.random.PRNGKey(1000 + key * 10_000 + t),
            s,
            jnp.asarray(actions, jnp.float32),
            c.params,
        )
        s = out[1]
    return out


# ------------------------------------------------------------------------------------ sensors
def slow_light(pos, heading, box_pos, emit, intensity, radius, p) -> np.ndarray:
    """The module docstring's light model, one robot, sensor and box at a time."""
    out = np.zeros((len(pos), 8))
    for i, (x, y) in enumerate(pos):
        for s, off in enumerate(LIGHT_ANGLES):
            total = 0.0
            for b, (bx, by) in enumerate(box_pos):
                gap = max(math.hypot(bx - x, by - y) - p.robot_radius - radius[b], 0.0)
                phi = heading[i] + float(off) - math.atan2(by - y, bx - x)
                total += (
                    emit[b]
                    * intensity[b]
                    * max(math.cos(phi), 0.0)
                    / (1 + (gap / p.light_falloff) ** 2)
                )
            out[i, s] = min(total, 1.0)
    return out


def test_light_model_matches_a_slow_reference(forage: Compiled) -> None:
    rng = np.random.default_rng(0)
    p = forage.params
    for _ in range(3):
        pos = rng.uniform(0.2, 2.8, (5, 2))
        heading = rng.uniform(-np.pi, np.pi, 5)
        box_pos = rng.uniform(0.2, 2.8, (4, 2))
        emit = np.array([1.0, 0.0, 1.0, 1.0])
        intensity = np.array([1.0, 1.0, 2.0, 0.5])
        radius = np.array([0.04, 0.08, 0.04, 0.08])
        got = forage.env.light_readings(
            jnp.asarray(pos, jnp.float32),
            jnp.asarray(heading, jnp.float32),
            jnp.asarray(box_pos, jnp.float32),
            jnp.asarray(emit, jnp.float32),
            jnp.asarray(intensity, jnp.float32),
            jnp.asarray(radius, jnp.float32),
            p,
        )
        np.testing.assert_allclose(
            np.asarray(got),
            slow_light(pos, heading, box_pos, emit, intensity, radius, p),
            atol=1e-5,
        )


def test_front_sensors_pass_the_find_threshold_near_a_box_only(forage: Compiled) -> None:
    p = forage.params
    r = p.robot_radius + p.small_box_radius
    # Facing a small box with body gaps of 0.02 m and 0.3 m; the other boxes are far away.
    s_near = place(forage, [[1.0, 1.5, 0.0]] * 3, [[1.0 + r + 0.02, 1.5], [2.8, 2.8], [2.8, 0.2]])
    s_far = place(forage, [[1.0, 1.5, 0.0]] * 3, [[1.0 + r + 0.3, 1.5], [2.8, 2.8], [2.8, 0.2]])
    near = np.asarray(s_near.last_obs[0])
    far = np.asarray(s_far.last_obs[0])
    assert near[OBS["light_0"]] > p.find_threshold and near[OBS["light_7"]] > p.find_threshold
    assert far[OBS["light_0"]] < p.find_threshold
    assert near[OBS["light_3"]] < 0.05  # a rear sensor sees little of a box ahead


def test_raycast_discs_hides_a_disc_per_origin() -> None:
    origins = jnp.array([[0.0, 0.0], [0.0, 0.0]])
    angles = jnp.zeros((2, 1))
    centres = jnp.array([[1.0, 0.0], [2.0, 0.0]])
    visible = jnp.array([[True, True], [False, True]])
    d = np.asarray(raycast_discs(origins, angles, centres, 0.25, visible, 5.0))
    np.testing.assert_allclose(d[:, 0], [0.75, 1.75], atol=1e-6)
    obstacles = Obstacles(
        circles=jnp.array([[1.0, 0.0, 0.25], [2.0, 0.0, 0.25]]),
        circle_active=jnp.array([True, True]),
        rects=jnp.zeros((0, 4)),
        rect_active=jnp.zeros((0,), bool),
    )
    all_seen = raycast_discs(origins, angles, centres, 0.25, jnp.ones((2, 2), bool), 5.0)
    np.testing.assert_allclose(
        np.asarray(all_seen), np.asarray(raycast_circles(origins, angles, obstacles, 5.0))
    )


# ------------------------------------------------------------------------------------ gripping
def test_small_box_is_gripped_carried_and_delivered(forage: Compiled) -> None:
    p = forage.params
    r = p.robot_radius + p.small_box_radius
    # Robot 0 touches box 0 ahead of it, 0.15 m from the nest centre; the others idle far away.
    robots = [[0.5 + 0.15, 0.5, math.pi], [2.5, 2.5, 0.0], [2.5, 1.5, 0.0]]
    boxes = [[0.65 - r - 0.005, 0.5], [2.0, 2.0], [1.5, 2.5]]
    s = place(forage, robots, boxes)
    obs, s, _reward, term, _trunc, info = forage.step(
        jax.random.PRNGKey(1), s, jnp.zeros((N, 2)), forage.params
    )
    assert int(s.grip[0]) == 0 and int(s.box_status[0]) == HELD
    assert int(s.grip[1]) == -1 and float(info["metrics"]["grips"]) == 1
    assert float(obs[0, OBS["attached"]]) == 1.0 and float(obs[0, OBS["big"]]) == 0.0
    # A held small box is dark: the light it gave is gone.
    assert float(s.last_obs[0, OBS["light_0"]]) < 0.2
    # Drive forward into the nest: the box rides in front and is delivered there.
    out = run(forage, s, [[1.0, 1.0], [0.0, 0.0], [0.0, 0.0]], 3)
    obs, s, _reward, term, _trunc, info = out
    m = info["metrics"]
    assert int(s.box_status[0]) == DELIVERED and int(s.grip[0]) == -1
    assert float(m["items_delivered"]) == 1.0
    assert float(m["time_item_01"]) == pytest.approx(float(s.delivery_time[0]))
    assert math.isnan(float(m["time_item_02"]))
    assert not bool(term[0])  # two boxes are still out


def test_big_box_needs_two_robots(forage: Compiled) -> None:
    p = forage.params
    rb = p.robot_radius + p.big_box_radius
    box = np.array([1.5, 1.5])
    # Robot 0 grips the big box from the west; robot 1 waits north of it, out of reach.
    robots = [
        [box[0] - rb - 0.005, box[1], 0.0],
        [box[0], box[1] + rb + 0.3, -math.pi / 2],
        [0.2, 2.8, 0.0],
    ]
    s = place(forage, robots, [box, [2.8, 0.2], [0.2, 0.2]], big=[True, False, False])
    s = run(forage, s, [[1.0, 1.0], [0.0, 0.0], [0.0, 0.0]], 1)[1]
    assert int(s.grip[0]) == 0
    gripped_at, box_at = np.asarray(s.pos[0]), np.asarray(s.box_pos[0])
    out = run(forage, s, [[1.0, 1.0], [0.0, 0.0], [0.0, 0.0]], 5)
    obs, s = out[0], out[1]
    # Anchored: full forward wheels, no translation; the box has not moved; it still shines.
    np.testing.assert_allclose(np.asarray(s.pos[0]), gripped_at, atol=1e-6)
    np.testing.assert_allclose(np.asarray(s.box_pos[0]), box_at, atol=1e-6)
    assert float(obs[0, OBS["partner"]]) == 0.0
    assert float(s.last_obs[1, OBS["light_0"]]) > 0.3  # robot 1 faces a lit box
    # Robot 1 drives down and grips: now both may move and the box sits between them.
    out = run(forage, s, [[0.0, 0.0], [1.0, 1.0], [0.0, 0.0]], 40)
    obs, s = out[0], out[1]
    assert int(s.grip[1]) == 0
    assert float(obs[0, OBS["partner"]]) == 1.0 and float(obs[1, OBS["partner"]]) == 1.0
    before = np.asarray(s.pos)
    out = run(forage, s, [[1.0, 1.0], [1.0, 1.0], [0.0, 0.0]], 5)
    s = out[1]
    assert np.linalg.norm(np.asarray(s.pos[0]) - before[0]) > 0.01
    np.testing.assert_allclose(np.asarray(s.box_pos[0]), np.asarray(s.pos[:2]).mean(0), atol=1e-5)
    # Robot 0 turns away while robot 1 drives on: past carry_max_gap the box drops.
    out = run(forage, s, [[-1.0, 1.0], [1.0, 1.0], [0.0, 0.0]], 60)
    s, m = out[1], out[5]["metrics"]
    assert float(m["drops"]) >= 1.0
    assert int(s.box_status[0]) in (FREE, HELD)  # dropped (and maybe gripped again)


def test_moving_box_stops_when_gripped(forage: Compiled) -> None:
    p = forage.params
    rb = p.robot_radius + p.big_box_radius
    box = np.array([1.5, 1.5])
    robots = [[box[0] - rb - 0.005, box[1], 0.0], [0.3, 2.7, 0.0], [2.7, 0.3, 0.0]]
    s = place(forage, robots, [box, [2.0, 2.5], [1.0, 2.5]], big=[True, False, False])
    s1 = run(forage, s, [[0.0, 0.0]] * N, 1)[1]
    assert int(s1.grip[0]) == 0
    s2 = run(forage, s1, [[0.0, 0.0]] * N, 29)[1]
    np.testing.assert_allclose(np.asarray(s2.box_pos[0]), np.asarray(s1.box_pos[0]), atol=1e-6)
    moved = np.linalg.norm(np.asarray(s2.box_pos[1:]) - np.array([[2.0, 2.5], [1.0, 2.5]]), axis=1)
    assert np.all(moved > 0.01)  # free boxes wander
    expected = 30 * p.dt * p.box_speed
    assert np.all(moved <= expected + 1e-5)


def test_episode_terminates_when_every_box_is_home(forage: Compiled) -> None:
    p = forage.params
    r = p.robot_radius + p.small_box_radius
    # Only box 0 is in play; its carrier is a step from the nest.
    robots = [[0.5 + 0.205, 0.5, math.pi], [2.5, 2.5, 0.0], [2.5, 1.5, 0.0]]
    s = place(
        forage,
        robots,
        [[0.705 - r, 0.5], [2.0, 2.0], [1.5, 2.5]],
        grip=[0, -1, -1],
        status=[HELD, 2, 2],
    )
    s = s.replace(box_status=jnp.array([HELD, 3, 3], jnp.int32))
    _obs, s, reward, term, _trunc, info = forage.step(
        jax.random.PRNGKey(0),
        s,
        jnp.asarray([[1.0, 1.0], [0, 0], [0, 0]], jnp.float32),
        forage.params,
    )
    m = info["metrics"]
    assert bool(np.all(term)) and float(m["all_delivered"]) == 1.0
    assert float(m["completion_time"]) == pytest.approx(float(s.time) * p.dt)
    expected = 1.0 / (float(m["completion_time"]) * float(m["path_length"]))
    assert float(m["efficiency"]) == pytest.approx(expected, rel=1e-5)
    # The carrier earned eq. 3's nest reward and the delivery reward on top of its progress.
    assert float(reward[0]) > p.nest_reward + p.delivery_reward


def test_search_reward_is_eq_1_and_2(forage: Compiled) -> None:
    p = forage.params
    r = p.robot_radius + p.small_box_radius
    robots = [[1.0, 1.5, 0.0], [2.5, 2.5, 0.0], [2.5, 0.5, 0.0]]
    s = place(forage, robots, [[1.0 + r + 0.08, 1.5], [2.9, 2.9], [0.1, 2.9]])
    prev = np.asarray(s.prev_light[0])
    _obs, s2, reward, *_ = forage.step(
        jax.random.PRNGKey(0), s, jnp.asarray([[0.5, 0.5], [0, 0], [0, 0]], jnp.float32), p
    )
    now = np.asarray(s2.last_obs[0, [OBS["light_0"], OBS["light_7"]]])
    found = float(now.max() > p.find_threshold)
    assert float(reward[0]) == pytest.approx(np.mean(now - prev) + p.find_reward * found, abs=1e-6)
    assert found == 1.0


# ------------------------------------------------------------------------------------ sub-tasks
def test_transport_task_starts_gripped_and_replaces_delivered_boxes(transport: Compiled) -> None:
    env, p = transport.env, transport.params
    _, s = transport.reset(jax.random.PRNGKey(3), p)
    grip = np.asarray(s.grip)
    np.testing.assert_array_equal(grip, [0, 0, 1, 2])  # one pair on the big box, two alone
    assert bool(s.box_big[0]) and not bool(s.box_big[1])
    obs = np.asarray(s.last_obs)
    assert np.all(obs[:, OBS["attached"]] == 1.0)
    np.testing.assert_array_equal(obs[:, OBS["partner"]], [1, 1, 0, 0])
    gap = obs[0, OBS["partner_gap"]] * p.carry_max_gap
    assert p.pair_gap_lo <= gap <= p.pair_gap_hi
    # Put robot 2 (alone on box 1) just outside the nest, facing it.
    s = s.replace(
        pos=s.pos.at[2].set(jnp.array([0.5 + 0.205, 0.5])), heading=s.heading.at[2].set(math.pi)
    )
    s = s.replace(box_pos=env._carry_layout(s.grip, s.pos, s.heading, s.box_pos, s.box_big, p)[0])
    s = s.replace(prev_nest=jnp.sqrt(jnp.sum((s.pos - jnp.array([0.5, 0.5])) ** 2, -1)))
    acts = jnp.asarray([[0, 0], [0, 0], [1, 1], [0, 0]], jnp.float32)
    obs, s2, reward, *_, info = transport.step(jax.random.PRNGKey(0), s, acts, p)
    assert float(info["metrics"]["items_delivered"]) == 1.0
    assert int(s2.grip[2]) == 1 and int(s2.box_status[1]) == HELD  # gripped again
    assert (
        float(jnp.linalg.norm(s2.pos[2] - jnp.array([0.5, 0.5]))) >= p.box_min_nest_distance - 0.2
    )
    # Eq. 4: progress + r_nest + cos/1000, with r_nest for a robot alone.
    assert float(reward[2]) == pytest.approx(0.25 * p.dt + p.nest_reward + p.cos_scale, abs=2e-3)


def test_pair_distance_reward_is_eq_5(transport: Compiled) -> None:
    p = transport.params
    _, s = transport.reset(jax.random.PRNGKey(5), p)
    # Standing still: no progress, far from the nest; the pair sits in the good gap range.
    _obs, s2, reward, *_ = transport.step(jax.random.PRNGKey(0), s, jnp.zeros((4, 2)), p)
    cos0 = float(np.asarray(s2.last_obs)[0, OBS["nest_cos"]])
    assert float(reward[0]) == pytest.approx(p.pair_reward + p.cos_scale * cos0, abs=1e-5)
    cos2 = float(np.asarray(s2.last_obs)[2, OBS["nest_cos"]])
    assert float(reward[2]) == pytest.approx(p.cos_scale * cos2, abs=1e-5)


def test_bad_configuration_names_the_field() -> None:
    with pytest.raises(ValueError, match="num_boxes"):
        stigmax.make("boxes-v0", max_boxes=4, num_boxes=5)
    with pytest.raises(ValueError, match="num_big_boxes"):
        stigmax.make("boxes-v0", num_boxes=2, num_big_boxes=3)
    with pytest.raises(ValueError, match="max_boxes"):
        stigmax.make("boxes-v0", task="transport", num_agents=8, max_boxes=4, num_big_boxes=0)
    with pytest.raises(ValueError, match="task"):
        stigmax.make("boxes-v0", task="fly")


def test_min_boxes_draws_the_box_count_per_episode() -> None:
    env = stigmax.make("boxes-v0", num_boxes=10, num_big_boxes=2, min_boxes=1)
    reset = jax.jit(jax.vmap(env.reset_env, in_axes=(0, None)))
    _, s = reset(jax.random.split(jax.random.PRNGKey(0), 64), env.default_params)
    used = np.asarray(jnp.sum(s.box_status != 3, 1))
    big = np.asarray(jnp.sum(s.box_big & (s.box_status != 3), 1))
    assert used.min() >= 1 and used.max() <= 10 and len(set(used.tolist())) >= 5
    np.testing.assert_array_equal(big, np.minimum(2, used))
    with pytest.raises(ValueError, match="min_boxes"):
        stigmax.make("boxes-v0", num_boxes=3, min_boxes=4)


def test_the_class_docstring_example_runs() -> None:
    """The spec's runnable example (the last part of BoxesEnv's docstring) runs as written."""
    code = inspect.getdoc(BoxesEnv).split("```python\n")[1].split("```")[0]
    exec(code, {})
