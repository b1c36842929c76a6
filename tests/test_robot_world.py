"""The simulated robots' world and the robot-side glue around it.

Covers :class:`~stigmax.robot.world.FoodWorld` (the shared items, gripper and camera) and
:class:`~stigmax.robot.world.Layout` against ``foraging-v0``, rectangles in the simulated ESP32
(ray casting and collisions), the runtime's gripper rules and position fixes, ``SimParams``
serialisation and its Mission Control config, ``MissionLink.check_params`` and ``stigmax robot``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from robot_stubs import SerialStub
from stigmax.mission.messages import Welcome
from stigmax.mission.server import MissionConfig
from stigmax.robot.cli import main_robot
from stigmax.robot.esp32_sim import SimulatedEsp32, cast_ray
from stigmax.robot.mission_link import MissionLink
from stigmax.robot.runtime import (
    RAY_ANGLES,
    FoodReading,
    ObservationBuilder,
    Odometry,
    RobotRuntime,
    RuntimeConfig,
    SimParams,
)
from stigmax.robot.serial_link import encode
from stigmax.robot.world import FoodWorld, Layout

ON_GROUND, CARRIED, DELIVERED = 0, 1, 2  # stigmax.scenarios.foraging's item status codes
FOOD = slice(5, 9)  # food_bearing_sin, food_bearing_cos, food_proximity, food_density


# ------------------------------------------------------------------------------------ the env
@dataclasses.dataclass
class Foraging:
    """One ``foraging-v0`` env and its seed-0 reset, shared by the module's tests."""

    env: Any
    observe: Callable[..., Any]
    obs: np.ndarray
    state: Any


@pytest.fixture(scope="module")
def foraging() -> Foraging:
    """The env with ``reset_env`` jitted on the instance.

    Why: ``Layout.from_env`` (and so ``stigmax robot --simulated``) calls ``reset_env`` eagerly,
    which compiles hundreds of small ops (~30 s on two cores, never cached on disk); one jit
    compile of the same function is cached by the test-wide compilation cache. The function and
    so the layout are the same.
    """
    import jax

    import stigmax

    env = stigmax.make("foraging-v0")
    env.reset_env = jax.jit(env.reset_env)
    obs, state = env.reset_env(jax.random.PRNGKey(0), env.default_params)
    return Foraging(env, jax.jit(_noiseless_observe(env)), np.asarray(obs), state)


def _noiseless_observe(env: Any) -> Callable[..., Any]:
    """``(state, params) -> (obs, food_distance)``, the env's noise-free observation.

    The method ``ForagingEnv._observe`` became the function ``foraging.observation.observe``
    when the scenario was split into a package; either is accepted.
    """
    unwrapped = getattr(env, "unwrapped", env)
    method = getattr(unwrapped, "_observe", None)
    if method is not None:
        return method
    from stigmax.scenarios.foraging.observation import observe

    return lambda state, params: observe(state, params, unwrapped.config, unwrapped._method)


# ------------------------------------------------------------------------------------ FoodWorld
def world_of(items: Sequence[Sequence[float]], **kw: float) -> FoodWorld:
    """A 2 m world (nest (1, 1), radius 0.15) with 5 cm reach and a 25 cm camera by default."""
    args: dict[str, float] = {"nest_radius": 0.15, "pickup_radius": 0.05, "sense_radius": 0.25}
    args.update(kw)
    return FoodWorld(items, nest=(1.0, 1.0), **args)


def test_grab_takes_the_nearest_item_in_reach_and_only_once() -> None:
    world = world_of([[0.5, 0.5], [0.53, 0.5], [1.5, 1.5]])
    assert world.grab(0.52, 0.5)  # 1 cm from the second item, 2 cm from the first
    np.testing.assert_array_equal(world.items_on_ground(), [[0.5, 0.5], [1.5, 1.5]])
    assert world.grab(0.52, 0.5)  # now the first one
    assert not world.grab(0.52, 0.5)  # both taken: neither can be taken again
    assert not world.grab(1.55 + 1e-6, 1.5)  # just beyond reach
    assert world.on_ground == 1
    assert world.grab(1.55 - 1e-6, 1.5)  # just within
    assert not world.grab(1.5, 1.5)  # nothing left at all
    assert (world.pickups, world.on_ground, world.total, world.delivered) == (3, 0, 3, 0)
    assert [e[0] for e in world.events] == ["pickup"] * 3


def race_for_one_item(threads: int = 8) -> tuple[FoodWorld, list[bool]]:
    """``threads`` grippers close on the world's only item at once (a barrier releases them)."""
    world = world_of([[1.0, 0.5]])
    barrier = threading.Barrier(threads)
    results: list[bool] = []
    lock = threading.Lock()

    def close_gripper() -> None:
        barrier.wait()
        got = world.grab(1.0, 0.5)
        with lock:
            results.append(got)

    workers = [threading.Thread(target=close_gripper) for _ in range(threads)]
    for t in workers:
        t.start()
    for t in workers:
        t.join(5.0)
    return world, results


def test_racing_grippers_take_a_single_item_exactly_once() -> None:
    """Eight simulated MCUs close on one item at the same moment: one of them gets it."""
    for _ in range(25):
        world, results = race_for_one_item(8)
        assert len(results) == 8 and results.count(True) == 1
        assert world.pickups == 1 and world.on_ground == 0


def test_racing_grippers_never_take_an_item_twice() -> None:
    world = world_of([[1.0, 0.5]] * 40)
    barrier = threading.Barrier(8)
    taken = [0] * 8

    def keep_grabbing(i: int) -> None:
        barrier.wait()
        while world.grab(1.0, 0.5):
            taken[i] += 1

    threads = [threading.Thread(target=keep_grabbing, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(5.0)
    assert sum(taken) == 40 and world.pickups == 40 and world.on_ground == 0


def test_release_delivers_inside_the_nest_and_drops_elsewhere() -> None:
    world = world_of([[0.5, 0.5], [0.6, 0.5]])
    assert world.grab(0.5, 0.5)
    world.release(1.05, 1.0)  # inside the nest: delivered for good
    assert world.delivered == 1 and world.on_ground == 1
    np.testing.assert_array_equal(world.items_on_ground(), [[0.6, 0.5]])
    assert not world.grab(1.05, 1.0)  # not back on the ground

    assert world.grab(0.6, 0.5)
    world.release(0.3, 1.7)  # outside: dropped where the robot stands
    assert world.delivered == 1 and world.on_ground == 1
    np.testing.assert_array_equal(world.items_on_ground(), [[0.3, 1.7]])
    seen = world.reading(0.3, 1.6, 0.0)
    assert seen is not None and seen.distance == pytest.approx(0.1)
    assert world.grab(0.31, 1.7)  # and grabbable there again
    assert world.events == [
        ("pickup", 0.5, 0.5),
        ("delivery", 1.05, 1.0),
        ("pickup", 0.6, 0.5),
        ("drop", 0.3, 1.7),
        ("pickup", 0.31, 1.7),
    ]
    assert world.pickups == 3


def test_total_counts_a_dropped_item_once() -> None:
    """``total`` is the items in the world (on the ground, carried or delivered): a drop moves
    an item, it does not make one (``SwarmResult`` reports ``delivered/total``)."""
    world = world_of([[0.5, 0.5], [0.6, 0.5]])
    for _ in range(3):
        assert world.grab(0.5, 0.5)
        world.release(0.5, 0.5)
    assert world.on_ground == 2
    assert world.total == 2


def test_reading_is_the_nearest_item_in_range_with_a_left_positive_bearing() -> None:
    world = world_of([[1.0, 1.2], [1.0, 1.3], [1.0, 0.5]])
    r = world.reading(1.0, 1.0, 0.0)  # 0.2 m to the left; 0.3 and 0.5 m are out of range
    assert r is not None
    assert (r.bearing, r.distance, r.count) == pytest.approx((math.pi / 2, 0.2, 1))
    r = world.reading(1.0, 1.0, math.pi / 2)  # facing it
    assert r is not None and r.bearing == pytest.approx(0.0, abs=1e-12)
    r = world.reading(1.0, 1.06, math.pi)  # facing -x: +y is to the right; both in range now
    assert r is not None
    assert (r.bearing, r.distance, r.count) == pytest.approx((-math.pi / 2, 0.14, 2))
    assert world.reading(0.2, 0.2, 0.0) is None  # nothing within sense_radius
    # The bearing is wrapped: heading 3.0, item at world angle -3.0 → 2π - 6 to the left.
    w2 = world_of([[1.0 + 0.1 * math.cos(-3.0), 1.0 + 0.1 * math.sin(-3.0)]])
    r = w2.reading(1.0, 1.0, 3.0)
    assert r is not None and r.bearing == pytest.approx(2 * math.pi - 6.0)
    assert world.grab(1.0, 1.2)  # a carried item is not seen
    assert world.reading(1.0, 1.0, 0.0) is None
    cam = world.camera(lambda: (1.0, 1.06, math.pi))
    assert cam() == world.reading(1.0, 1.06, math.pi)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"nest_radius": -0.1}, "nest_radius"),
        ({"pickup_radius": math.nan}, "pickup_radius"),
        ({"sense_radius": math.inf}, "sense_radius"),
        ({"sense_radius": "0.25"}, "sense_radius"),
        ({"items": [[0.5, math.nan]]}, "items"),
    ],
)
def test_food_world_refuses_bad_arguments_naming_them(kwargs: dict[str, Any], field: str) -> None:
    args: dict[str, Any] = {
        "items": [[0.5, 0.5]],
        "nest": (1.0, 1.0),
        "nest_radius": 0.15,
        "pickup_radius": 0.05,
        "sense_radius": 0.25,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=field):
        FoodWorld(**args)


def test_food_world_refuses_items_that_are_not_xy_pairs() -> None:
    with pytest.raises(ValueError, match="items"):
        FoodWorld([[0.5, 0.5, 0.0], [1.5, 1.5, 0.0]], (1.0, 1.0), 0.15, 0.05, 0.25)


# ------------------------------------------------------------------------- world vs simulator
def test_camera_gives_the_simulators_food_features(foraging: Foraging) -> None:
    """A robot's camera over the world must feed the policy the food features it trained on."""
    import jax.numpy as jnp

    env, state = foraging.env, foraging.state
    p = env.default_params
    params = SimParams.from_env(env)
    assert params == SimParams()  # the defaults are foraging-v0's
    n = env.num_agents

    # The reset (agents at the nest, food out of sight) and a state with every agent near food,
    # some right on carried items (which must not be seen) and some items delivered.
    items = np.asarray(state.items, np.float64)
    status = np.full(len(items), ON_GROUND, np.int32)
    status[:8] = CARRIED
    status[50:55] = DELIVERED
    rng = np.random.default_rng(0)
    pos = np.empty((n, 2))
    pos[:8] = items[:8] + np.array([0.03, 0.0])
    for j in range(8, n):
        r, a = rng.uniform(0.3, 2.3), rng.uniform(-math.pi, math.pi)
        pos[j] = items[10 + 5 * (j - 8)] + r * np.array([math.cos(a), math.sin(a)])
    pos = np.clip(pos, 0.2, 19.8)
    heading = rng.uniform(-math.pi, math.pi, n)
    moved = state.replace(
        pos=jnp.asarray(pos, jnp.float32),
        heading=jnp.asarray(heading, jnp.float32),
        item_status=jnp.asarray(status),
    )
    moved_obs = np.asarray(foraging.observe(moved, p)[0])
    assert np.sum(moved_obs[:, 7] > 0) >= n - 2 and moved_obs[:, 8].max() >= 0.3  # food is seen

    builder = ObservationBuilder(params)
    for st, obs in ((state, foraging.obs), (moved, moved_obs)):
        ground = np.asarray(st.items, np.float64)[np.asarray(st.item_status) == ON_GROUND]
        world = FoodWorld(ground, params.nest, params.nest_radius, p.pickup_radius, 2.5)
        xy, head = np.asarray(st.pos, np.float64), np.asarray(st.heading, np.float64)
        for i in range(n):
            pose = (float(xy[i, 0]), float(xy[i, 1]), float(head[i]))
            food = world.camera(lambda pose=pose: pose)()
            mine = builder.build(pose=pose, food=food)
            np.testing.assert_allclose(mine[FOOD], obs[i, FOOD], atol=1e-5, err_msg=f"agent {i}")


def test_layout_from_env_is_the_reset_layout_scaled(foraging: Foraging) -> None:
    import jax

    env = foraging.env
    same = Layout.from_env(env)  # seed 0, unscaled: the fixture's reset
    st = foraging.state
    np.testing.assert_array_equal(same.items, np.asarray(st.items, np.float64))
    assert same.arena_size == 20.0 and same.nest == (10.0, 10.0) and same.nest_radius == 1.5

    p = env.default_params.replace(num_active_sources=2)  # a third of the items unused
    _, st = env.reset_env(jax.random.PRNGKey(3), p)
    lay = Layout.from_env(env, seed=3, scale=0.1, params=p)
    status = np.asarray(st.item_status)
    assert np.sum(status == ON_GROUND) == 40
    np.testing.assert_allclose(
        lay.items, np.asarray(st.items, np.float64)[status == ON_GROUND] * 0.1, rtol=1e-12
    )
    obstacles = st.obstacles
    circles = np.asarray(obstacles.circles, np.float64)[np.asarray(obstacles.circle_active)]
    rects = np.asarray(obstacles.rects, np.float64)[np.asarray(obstacles.rect_active)]
    assert len(lay.circles) == p.num_circle_obstacles and len(lay.rects) == p.num_rect_obstacles
    np.testing.assert_allclose(np.array(lay.circles), circles * 0.1, rtol=1e-12)
    np.testing.assert_allclose(np.array(lay.rects).reshape(-1, 4), rects * 0.1, rtol=1e-12)
    assert lay.arena_size == pytest.approx(2.0)
    assert lay.nest == pytest.approx((1.0, 1.0))
    assert lay.nest == pytest.approx(tuple(np.asarray(st.nest, np.float64) * 0.1))
    assert lay.nest_radius == pytest.approx(0.15)
    world = FoodWorld.from_layout(lay, pickup_radius=0.05, sense_radius=0.25)
    assert world.total == world.on_ground == 40 and world.nest == lay.nest


# --------------------------------------------------------------------------------- rectangles
ARENA = (2.0, 2.0)
CIRCLES = ((0.5, 1.5, 0.2), (1.4, 0.6, 0.25))
RECTS = ((0.2, 0.2, 0.7, 0.5), (1.1, 1.2, 1.8, 1.5))


def _blocked(px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Points inside an obstacle or outside the arena."""
    out = (px < 0.0) | (px > ARENA[0]) | (py < 0.0) | (py > ARENA[1])
    for cx, cy, r in CIRCLES:
        out |= (px - cx) ** 2 + (py - cy) ** 2 <= r * r
    for x0, y0, x1, y1 in RECTS:
        out |= (px >= x0) & (px <= x1) & (py >= y0) & (py <= y1)
    return out


def marched_ray(x: float, y: float, angle: float, max_range: float, step: float = 1e-4) -> float:
    """The slow reference: walk along the ray until the first blocked point."""
    t = np.arange(1, int(max_range / step) + 1) * step
    hit = _blocked(x + t * math.cos(angle), y + t * math.sin(angle))
    return float(t[np.argmax(hit)]) if hit.any() else max_range


def test_cast_ray_with_rects_matches_a_marched_ray() -> None:
    rng = np.random.default_rng(1)
    origins = []
    while len(origins) < 250:
        x, y = rng.uniform(0.01, 1.99, 2)
        near = np.array([[x, y]]) + 1e-3 * np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]])
        if not _blocked(near[:, 0], near[:, 1]).any():  # clear of obstacles, by a margin
            origins.append((float(x), float(y)))
    axis = [0.0, math.pi / 2, math.pi, -math.pi / 2]  # rays parallel to the rects' sides
    angles = [axis[i % 4] if i % 5 == 0 else rng.uniform(-math.pi, math.pi) for i in range(250)]
    hits = 0
    for (x, y), a in zip(origins, angles, strict=True):
        got = cast_ray(x, y, a, ARENA, CIRCLES, 3.0, RECTS)
        want = marched_ray(x, y, a, 3.0)
        assert got == pytest.approx(want, abs=2e-4), (x, y, a)
        short = cast_ray(x, y, a, ARENA, CIRCLES, 0.3, RECTS)
        assert short == pytest.approx(min(want, 0.3), abs=2e-4)
        without = cast_ray(x, y, a, ARENA, CIRCLES, 3.0)
        hits += int(got < without - 1e-6)  # a rect is the first thing this ray meets
    assert hits >= 25  # the rects were really in the way of many rays
    assert cast_ray(0.4, 0.3, 0.7, ARENA, CIRCLES, 3.0, RECTS) == 0.0  # inside a rect
    assert cast_ray(1.5, 1.3, -2.0, ARENA, (), 3.0, RECTS) == 0.0


def _rect_distance(x: float, y: float, rect: Sequence[float]) -> float:
    x0, y0, x1, y1 = rect
    return math.hypot(x - min(max(x, x0), x1), y - min(max(y, y0), y1))


@pytest.mark.parametrize(
    ("rect", "start", "end", "centre_ray"),
    [
        ((1.2, 0.8, 1.4, 1.2), (0.5, 1.0, 0.0), (1.15, 1.0), 0.05),  # +x at the left face
        ((1.2, 0.8, 1.4, 1.2), (1.3, 1.7, -math.pi / 2), (1.3, 1.25), 0.05),  # -y at the top
        # 45 deg at the bottom face of a box reaching the right wall: slides into the corner.
        ((1.2, 0.8, 2.0, 1.2), (1.0, 0.3, math.pi / 4), (1.95, 0.75), None),
    ],
)
def test_sim_robot_driven_into_a_rect_touches_it_and_never_overlaps(
    rect: tuple[float, float, float, float],
    start: tuple[float, float, float],
    end: tuple[float, float],
    centre_ray: float | None,
) -> None:
    sim = SimulatedEsp32(rects=[rect], start_pose=start)
    rr = sim.robot_radius
    for seq in range(1, 16):  # 15 x 0.4 s at 0.3 m/s: 1.8 m, more than the way there
        sim.protocol.feed(encode({"seq": seq, "t": "cmd", "l": 0.3, "r": 0.3}))
        for _ in range(40):
            sim.step()
            x, y, _ = sim.pose
            assert _rect_distance(x, y, rect) >= rr - 1e-9, sim.pose
    x, y, _ = sim.pose
    assert (x, y) == pytest.approx(end)
    assert _rect_distance(x, y, rect) == pytest.approx(rr, abs=1e-9)  # touching it
    if centre_ray is not None:
        assert sim.scan()[2] == pytest.approx(centre_ray, abs=1e-4)  # the ray sees the face


@pytest.mark.parametrize(
    "rect",
    [
        (1.0, 1.0, 0.5, 1.5),  # x_min > x_max
        (1.0, 1.0, 1.0, 1.5),  # empty
        (1.0, 1.5, 1.2, 1.5),
        (1.0, 1.0, 1.5),  # too short
        (1.0, 1.0, 1.5, 1.5, 0.0),  # too long
        (1.0, math.nan, 1.5, 1.5),
        (1.0, 1.0, math.inf, 1.5),
    ],
)
def test_sim_refuses_bad_rects(rect: tuple[float, ...]) -> None:
    with pytest.raises(ValueError, match=r"rects\[1\]"):
        SimulatedEsp32(rects=[(0.1, 0.1, 0.2, 0.2), rect], start_pose=(0.5, 0.5, 0.0))


def test_sim_refuses_a_start_inside_a_rect() -> None:
    with pytest.raises(ValueError, match="start_pose"):
        SimulatedEsp32(rects=[(0.9, 0.9, 1.2, 1.2)], start_pose=(0.87, 1.0, 0.0))


# ------------------------------------------------------------------------------ the gripper
PARAMS = SimParams().scaled(0.1, dt=0.5)  # 2 m arena, nest (1, 1) r 0.15, reach 0.05 m
PER_M = 360 / (2 * math.pi * 0.02)  # encoder ticks per metre
HELLO: dict[str, Any] = {
    "t": "hello",
    "ang": [round(a, 6) for a in RAY_ANGLES],
    "tpr": 360,
    "wr": 0.02,
    "wb": 0.1,
    "vmax": 0.3,
    "ms": 0,
    "grip": True,
}
BARE_HELLO = {k: v for k, v in HELLO.items() if k != "grip"}  # an MCU without the servo


def state(hold: bool | None, enc: tuple[int, int] = (0, 0)) -> dict[str, Any]:
    """A ``state`` frame; ``hold`` None leaves the field out (no gripper)."""
    frame: dict[str, Any] = {
        "t": "state",
        "enc_l": enc[0],
        "enc_r": enc[1],
        "tof": [2.0] * 5,
        "wd": False,
        "ms": 0,
    }
    if hold is not None:
        frame["hold"] = hold
    return frame


class GripLink(SerialStub):
    """A SerialLink stand-in that also records ``grip(close)`` calls."""

    def __init__(self, frames: list[list[dict[str, Any]]]) -> None:
        super().__init__(frames)
        self.grips: list[bool] = []

    def grip(self, close: bool) -> bool:
        self.grips.append(close)
        return True


class Forward:
    """A policy that always drives forward without depositing (its choice does not matter)."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.array([0, 0], np.int64)

    def reset(self) -> None:
        pass


def runtime(
    link: SerialStub,
    *,
    food: FoodReading | None = None,
    start: tuple[float, float, float] = (1.0, 1.0, 0.0),
    auto_grip: bool = True,
    carrying_sensor: Callable[[], bool] | None = None,
    position_fix: Callable[[], tuple[float, float] | None] | None = None,
) -> RobotRuntime:
    return RobotRuntime(
        Forward(),
        ObservationBuilder(PARAMS),
        link,
        config=RuntimeConfig(tof_max_range=2.0, start_pose=start, auto_grip=auto_grip),
        food_sensor=lambda: food,
        carrying_sensor=carrying_sensor,
        position_fix=position_fix,
    )


def test_gripper_closes_on_food_in_reach_then_opens_in_the_nest() -> None:
    link = GripLink([[HELLO, state(False)], [state(True)]])
    rt = runtime(link, food=FoodReading(bearing=0.3, distance=0.04, count=2), start=(1.05, 1, 0))
    first = rt.step()
    assert first.grip is True and link.grips == [True] and first.obs[0] == 0.0
    second = rt.step()  # now holding, and odometry puts it in the nest
    assert second.grip is False and link.grips == [True, False] and second.obs[0] == 1.0


@pytest.mark.parametrize(
    ("food", "grip"),
    [
        (FoodReading(0.0, PARAMS.pickup_radius, 1), True),  # reach is inclusive, as simulated
        (FoodReading(0.0, PARAMS.pickup_radius + 1e-6, 1), None),  # just beyond
        (FoodReading(0.0, 0.01, 0), None),  # sees nothing
        (None, None),
    ],
)
def test_gripper_closes_only_on_food_within_pickup_radius(
    food: FoodReading | None, grip: bool | None
) -> None:
    link = GripLink([[HELLO, state(False)]])
    res = runtime(link, food=food, start=(0.5, 0.5, 0.0)).step()
    assert res.acted and res.grip is grip
    assert link.grips == ([] if grip is None else [grip])


def test_gripper_does_nothing_while_holding_outside_the_nest() -> None:
    link = GripLink([[HELLO, state(True)]])
    res = runtime(link, food=FoodReading(0.0, 0.01, 1), start=(1.2, 1.0, 0.0)).step()
    assert res.grip is None and link.grips == [] and res.obs[0] == 1.0


@pytest.mark.parametrize(("hold", "sensor"), [(False, True), (True, False)])
def test_carrying_follows_the_mcus_hold_over_a_carrying_sensor(hold: bool, sensor: bool) -> None:
    link = GripLink([[HELLO, state(hold)]])
    res = runtime(link, start=(0.5, 0.5, 0.0), carrying_sensor=lambda: sensor).step()
    assert res.obs[0] == float(hold)
    bare = SerialStub([[BARE_HELLO, state(None)]])  # no hold field: the sensor is all there is
    res = runtime(bare, start=(0.5, 0.5, 0.0), carrying_sensor=lambda: sensor).step()
    assert res.obs[0] == float(sensor)


def test_no_grip_commands_without_auto_grip_or_a_gripper() -> None:
    reach = FoodReading(0.0, 0.01, 1)
    off = GripLink([[HELLO, state(False)]])
    assert runtime(off, food=reach, auto_grip=False).step().grip is None and off.grips == []
    bare = GripLink([[BARE_HELLO, state(None)]])  # the MCU has no servo
    assert runtime(bare, food=reach).step().grip is None and bare.grips == []
    no_cmd = SerialStub([[HELLO, state(False)]])  # a link that cannot send grip frames
    res = runtime(no_cmd, food=reach).step()
    assert res.acted and res.grip is None
    # A state with ``hold`` tells of a gripper even when the hello did not.
    told = GripLink([[BARE_HELLO, state(False)]])
    assert runtime(told, food=reach).step().grip is True and told.grips == [True]


def test_position_fix_resets_the_odometry_position_and_keeps_its_heading() -> None:
    start = (1.0, 1.0, 0.5)
    enc1 = (round(0.03 * PER_M), round(0.05 * PER_M))  # a left arc: the heading changes
    enc2 = (enc1[0] + round(0.05 * PER_M), enc1[1] + round(0.05 * PER_M))
    link = GripLink([[HELLO, state(False)], [state(False, enc1)], [state(False, enc2)]])
    fixes: list[tuple[float, float] | None] = [None, (0.3, 0.4), None]
    rt = runtime(link, start=start, position_fix=lambda: fixes.pop(0))

    ref = Odometry(0.1, 0.02, 360, start)
    ref.update(0, 0)
    assert rt.step().pose == pytest.approx(start)
    _, _, heading = ref.update(*enc1)
    assert abs(heading - 0.5) > 0.1
    fixed = rt.step()
    assert fixed.pose == pytest.approx((0.3, 0.4, heading))
    assert rt.odometry is not None and rt.odometry.pose == pytest.approx((0.3, 0.4, heading))
    want = ObservationBuilder(PARAMS).build(pose=(0.3, 0.4, heading), rays=[None] * 5)
    np.testing.assert_allclose(fixed.obs[9:13], want[9:13], atol=1e-6)  # the nest features
    ref.reset((0.3, 0.4, heading))
    after = rt.step()  # no fix: odometry carries on from the fixed position
    assert after.pose == pytest.approx(ref.update(*enc2))


# ------------------------------------------------------------------------------ SimParams
def test_sim_params_dict_round_trip_and_unknown_keys() -> None:
    for p in (SimParams(), PARAMS, dataclasses.replace(PARAMS, pheromone_enabled=False)):
        d = p.to_dict()
        assert SimParams.from_dict(d) == p
        assert SimParams.from_dict(json.loads(json.dumps(d))) == p  # what an export stores
    with pytest.raises(ValueError, match="speeed"):
        SimParams.from_dict({**SimParams().to_dict(), "speeed": 1.0})
    with pytest.raises(ValueError, match="patch_radius"):  # a property, not a field
        SimParams.from_dict({"patch_radius": 3})


@pytest.mark.parametrize("params", [SimParams(), SimParams().scaled(0.1, dt=0.1), PARAMS])
def test_mission_config_is_a_valid_matching_mission_control_config(
    params: SimParams, tmp_path: Path
) -> None:
    mc = params.mission_config()
    cfg = MissionConfig.from_mapping({**mc, "data_dir": tmp_path})
    assert cfg.tick_hz == pytest.approx(1.0 / params.dt)
    assert cfg.patch_radius == params.patch_radius + 1
    assert (cfg.arena_size, cfg.grid_size) == (params.arena_size, params.grid_size)
    assert cfg.neighbour_radius == params.neighbour_radius
    assert (cfg.evaporation, cfg.diffusion) == (params.evaporation, params.diffusion)
    # A server started with it passes the robot's own check.
    link = MissionLink("ws://127.0.0.1:9/robot", "r1", "secret")
    try:
        link.welcome = Welcome(
            robot_id="r1",
            arena_size=cfg.arena_size,
            grid_size=cfg.grid_size,
            patch_radius=cfg.patch_radius,
            tick_hz=cfg.tick_hz,
            neighbour_radius=cfg.neighbour_radius,
        )
        link.check_params(params)
    finally:
        assert link.close(drain_s=0.1) == 0


# ------------------------------------------------------------------------------ MissionLink
@pytest.fixture
def mission_link() -> Iterator[MissionLink]:
    """A link that never connects (check_params only reads the welcome)."""
    link = MissionLink("ws://127.0.0.1:9/robot", "r1", "secret")
    yield link
    assert link.close(drain_s=0.1) == 0


def welcome(**kw: Any) -> Welcome:
    """The welcome of a server that matches :data:`PARAMS`, with ``kw`` changed."""
    fields: dict[str, Any] = {
        "robot_id": "r1",
        "arena_size": 2.0,
        "grid_size": 64,
        "patch_radius": PARAMS.patch_radius,
        "tick_hz": 2.0,
        "neighbour_radius": 0.2,
    }
    fields.update(kw)
    return Welcome(**fields)


def test_check_params_needs_the_welcome(mission_link: MissionLink) -> None:
    with pytest.raises(RuntimeError, match="connect"):
        mission_link.check_params(PARAMS)


@pytest.mark.parametrize(
    "kw", [{}, {"neighbour_radius": None}, {"patch_radius": PARAMS.patch_radius + 2}]
)
def test_check_params_accepts_a_matching_server(
    mission_link: MissionLink, kw: dict[str, Any]
) -> None:
    mission_link.welcome = welcome(**kw)
    mission_link.check_params(PARAMS)


@pytest.mark.parametrize(
    ("kw", "names"),
    [
        ({"arena_size": 2.5}, ["arena_size"]),
        ({"grid_size": 32}, ["grid_size"]),
        ({"patch_radius": PARAMS.patch_radius - 1}, ["patch_radius"]),
        ({"neighbour_radius": 0.3}, ["neighbour_radius"]),
        ({"tick_hz": 10.0}, ["tick_hz"]),
        (
            {"arena_size": 20.0, "grid_size": 128, "patch_radius": 0, "neighbour_radius": 2.0},
            ["arena_size", "grid_size", "patch_radius", "neighbour_radius"],
        ),
    ],
)
def test_check_params_names_each_mismatch(
    mission_link: MissionLink, kw: dict[str, Any], names: list[str]
) -> None:
    mission_link.welcome = welcome(**kw)
    with pytest.raises(ValueError) as info:
        mission_link.check_params(PARAMS)
    message = str(info.value)
    for name in ["arena_size", "grid_size", "patch_radius", "neighbour_radius"]:
        assert (f"{name}:" in message) == (name in names), message


# ------------------------------------------------------------------------------ the CLI
@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--policy", "nope", "--simulated", "1", "--duration", "1"], "--policy"),
        (["--policy", "rules"], "exactly one of --serial"),
        (["--policy", "rules", "--serial", "/dev/null", "--simulated", "2"], "exactly one"),
        (
            ["--policy", "rules", "--simulated", "2", "--server", "ws://x", "--duration", "1"],
            "--tokens",
        ),
        (["--policy", "rules", "--simulated", "2"], "--duration"),
        (["--policy", "rules", "--dt", "0", "--print-mission-config"], "--dt"),
    ],
)
def test_robot_cli_refuses_bad_input(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main_robot(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("stigmax robot: error: ") and needle in err, err


def test_robot_cli_prints_the_mission_config(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--policy", "rules", "--print-mission-config", "--arena-size", "2", "--dt", "0.1"]
    assert main_robot(argv) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["arena_size"] == 2.0 and cfg["tick_hz"] == 10.0
    assert cfg == SimParams().scaled(0.1, dt=0.1).mission_config()


def test_robot_cli_runs_simulated_robots_without_mission_control(
    foraging: Foraging, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import stigmax

    made: list[str] = []

    def make(name: str, **kw: Any) -> Any:
        made.append(name)
        return foraging.env  # the same env, its reset already compiled (see the fixture)

    monkeypatch.setattr(stigmax, "make", make)
    argv = ["--simulated", "2", "--policy", "rules", "--arena-size", "2", "--dt", "0.1"]
    assert main_robot([*argv, "--duration", "3"]) == 0
    out = capsys.readouterr()
    assert made == ["foraging-v0"]
    summary = out.out.strip().splitlines()[-1]
    assert "2 robots" in summary and "0 robot failures" in summary, out
