"""ONNX export (flax == numpy == onnxruntime, the int8 gate) and the robot runtime (the simulator's
observation rebuilt from robot measurements, wheel commands, one control step)."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import onnx
import onnxruntime as ort
import pytest

import stigmax
from robot_stubs import SerialStub
from stigmax import export as X
from stigmax.core import field, kinematics
from stigmax.core.sensors import raycast_obstacles, raycast_walls
from stigmax.nets import Actor
from stigmax.robot import runtime as R
from stigmax.robot.esp32_sim import integrate_pose
from stigmax.scenarios import foraging as F
from stigmax.scenarios.foraging.baselines import AntRulesPolicy

OBS_DIM = 23
NVEC = (5, 2)


# ------------------------------------------------------------------------------------------ helpers
def random_actor(
    recurrent: bool, layer_norm: bool, activation: str, hidden: int = 16, seed: int = 0
) -> tuple[Actor, Any]:
    """An Actor with every parameter random (not the init's zero biases and tiny head), so every
    term of the forward pass shows in the comparison."""
    actor = Actor(
        num_actions=NVEC,
        hidden=hidden,
        activation=activation,
        recurrent=recurrent,
        layer_norm=layer_norm,
    )
    params = actor.init(
        jax.random.key(seed),
        actor.initialize_carry(1),
        jnp.zeros((1, OBS_DIM)),
        jnp.zeros((1,), bool),
        method="step",
    )
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.key(seed + 1), len(leaves))
    leaves = [
        0.5 * jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves, strict=True)
    ]
    return actor, jax.tree_util.tree_unflatten(tree, leaves)


def flax_step(actor: Actor, params: Any) -> Any:
    """Jitted flax step returning the concatenated logits ``[N, 7]`` and the next carry."""

    @jax.jit
    def step(obs: jax.Array, h: jax.Array) -> tuple[jax.Array, jax.Array]:
        carry, dist = actor.apply(params, h, obs, jnp.zeros((obs.shape[0],), bool), method="step")
        flat = [dist.logits[:, k, :n] for k, n in enumerate(NVEC)]
        return jnp.concatenate(flat, axis=-1), carry

    return step


TINY = {
    "env_config.num_agents": 4,
    "env_config.max_steps": 12,
    "algo.num_envs": 2,
    "algo.rollout_len": 10,
    "algo.total_env_steps": 40,
    "algo.hidden": 8,
    "run.log_every": 2,
    "run.eval_episodes": 1,
    "run.progress": False,
}


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A barely trained foraging run (40 env steps); its tests share the ``xdist_group`` mark
    ``export_tiny_run``, so ``--dist loadgroup`` trains it once."""
    from stigmax.training import train

    root = Path(__file__).resolve().parent.parent
    out = tmp_path_factory.mktemp("export") / "run"
    return train(root / "configs" / "train" / "foraging.yaml", TINY, out=out)


PEAK = 100.0
"""How much :func:`peaked_run` scales the policy head's kernel."""


@pytest.fixture(scope="module")
def peaked_run(tiny_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the tiny run whose latest checkpoint has the policy head's kernel scaled by
    :data:`PEAK`. The tiny run is barely trained: its head (init gain 0.01) spans 0.045 logits and
    its greedy actions hinge on the head's bias, so they flip on any noise. Scaled, the logits span
    a few units and follow the observation through the trunk, which is what int8 quantizes (the
    head stays float32): a flipped action or a large logit error then means int8 is wrong."""
    import shutil

    from stigmax.training import CHECKPOINT_DIR, load_run
    from stigmax.training.checkpoint import Checkpointer

    run = tmp_path_factory.mktemp("peaked") / "run"
    shutil.copytree(tiny_run, run)
    _, ts = load_run(run)

    def peak(path: Any, x: Any) -> Any:
        keys = [getattr(k, "key", None) for k in path]
        return x * PEAK if keys[-3:] == ["head", "Dense_0", "kernel"] else x

    params = jax.tree_util.tree_map_with_path(peak, ts.actor_params)
    assert not jax.tree_util.tree_all(
        jax.tree_util.tree_map(lambda a, b: bool(np.array_equal(a, b)), params, ts.actor_params)
    )
    with Checkpointer(run / CHECKPOINT_DIR) as ckpt:
        step = ckpt.latest_step()
        ckpt.save(step + 1, ts.replace(actor_params=params), ckpt.restore_metadata(step))
    return run


# ------------------------------------------------------------------------------------------ export
@pytest.mark.parametrize(
    ("recurrent", "layer_norm", "activation"),
    [(True, False, "relu"), (True, True, "gelu"), (False, True, "tanh"), (False, False, "elu")],
)
def test_flax_numpy_onnx_agree_on_random_inputs(
    recurrent: bool, layer_norm: bool, activation: str
) -> None:
    actor, params = random_actor(recurrent, layer_norm, activation)
    spec = X.actor_spec(actor, OBS_DIM)
    params_np = jax.tree_util.tree_map(np.asarray, params)
    sess = X.session(X.build_onnx_model(spec, params_np))
    step = flax_step(actor, params)
    rng = np.random.default_rng(0)
    n = 5
    h_f = np.zeros((n, spec.state_size), np.float32)
    h_n, h_o = h_f.copy(), h_f.copy()
    for _ in range(20):  # the carry runs through all three for 20 steps, each its own
        obs = rng.normal(size=(n, OBS_DIM)).astype(np.float32)
        lf, h_f = (np.asarray(a) for a in step(obs, h_f))
        ln, h_n = X.numpy_forward(params_np, obs, h_n, activation=activation)
        lo, h_o, acts = sess.run(["logits", "h_out", "actions"], {"obs": obs, "h_in": h_o})
        np.testing.assert_allclose(ln, lf, atol=1e-5)
        np.testing.assert_allclose(lo, lf, atol=1e-5)
        np.testing.assert_allclose(h_n, h_f, atol=1e-5)
        np.testing.assert_allclose(h_o, h_f, atol=1e-5)
        np.testing.assert_array_equal(acts, X.greedy_actions(lf, NVEC))
    assert h_f.shape == (n, 16 if recurrent else 0)
    if recurrent:
        assert np.abs(h_f).max() > 0.1  # the state really evolved


@pytest.mark.xdist_group("export_tiny_run")
def test_exported_run_matches_flax_over_a_rollout(tiny_run: Path, tmp_path: Path) -> None:
    from stigmax.training import load_run

    path = tmp_path / "policy.onnx"
    report = X.export_onnx(tiny_run, path)
    assert path.is_file() and path.stat().st_size == report.float_bytes
    assert report.float_max_error <= 1e-5 and report.float_us > 0 and not report.int8
    setup, ts = load_run(tiny_run)
    env, actor = setup.env, setup.trainer.actor
    step = flax_step(actor, ts.actor_params)
    params_np = jax.tree_util.tree_map(np.asarray, ts.actor_params)
    robots = [R.OnnxPolicy(path) for _ in range(env.num_agents)]  # one per agent, own state
    # The export carries the training env's constants, so a robot builds the same observation.
    assert robots[0].sim_params == R.SimParams.from_env(env)
    obs, state = jax.jit(env.reset)(jax.random.key(3))
    env_step = jax.jit(env.step)
    h_f = np.asarray(actor.initialize_carry(env.num_agents))
    h_n = h_f.copy()
    for t in range(20):
        o = np.asarray(obs)
        lf, h_f = (np.asarray(a) for a in step(o, h_f))
        ln, h_n = X.numpy_forward(params_np, o, h_n)
        acts = np.stack([robot.act(o[i]) for i, robot in enumerate(robots)])
        lo = np.stack([robot.logits for robot in robots])
        h_o = np.concatenate([robot.h for robot in robots])
        np.testing.assert_allclose(ln, lf, atol=1e-5, err_msg=f"numpy, step {t}")
        np.testing.assert_allclose(lo, lf, atol=1e-5, err_msg=f"onnx, step {t}")
        np.testing.assert_allclose(h_o, h_f, atol=1e-5, err_msg=f"onnx state, step {t}")
        np.testing.assert_array_equal(acts, X.greedy_actions(lf, NVEC))
        obs, state, *_ = env_step(jax.random.key(100 + t), state, jnp.asarray(acts, jnp.int32))
    robots[0].reset()
    assert not robots[0].h.any()


@pytest.mark.xdist_group("export_tiny_run")
def test_int8_export_is_accepted_and_reports_sane_numbers(peaked_run: Path, tmp_path: Path) -> None:
    path = tmp_path / "policy_int8.onnx"
    report = X.export_onnx(peaked_run, path, int8=True, check_steps=60)
    assert report.int8 and path.stat().st_size == report.int8_bytes > 0
    assert report.check_steps == 60 and report.agent_steps == 60 * 4
    assert report.logit_range > 1.0  # peaked: the unscaled head spans 0.045
    # Measured on AVX2 (uint8 weights): no flipped action, logit error 0.16% of the range. The
    # old full-range int8 weights gave 6.7% there (saturated 16-bit sums): 1% catches that.
    assert 0.0 <= report.action_disagreement <= X.MAX_ACTION_DISAGREEMENT
    assert 0.0 < report.relative_logit_error <= 0.01 < X.MAX_LOGIT_ERROR
    assert report.relative_logit_error == pytest.approx(report.max_logit_error / report.logit_range)
    assert 0.0 < report.max_state_error < 0.5
    assert report.float_bytes > 0 and report.float_us > 0 and report.int8_us > 0
    assert report.int8_cpu == X.cpu_instruction_set()
    assert report.quantization == X.QUANT_OPTIONS.metadata()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    meta = sess.get_modelmeta().custom_metadata_map
    assert meta["action_nvec"] == "5,2" and "int8" in meta["quantization"]
    assert meta["quantization_options"] == report.quantization
    assert meta["int8_check_cpu"] == report.int8_cpu and meta["int8_check_steps"] == "60"
    assert float(meta["int8_max_logit_error"]) == pytest.approx(report.max_logit_error, abs=1e-6)
    assert any(n.op_type == "MatMulInteger" for n in _graph_nodes(path))
    text = report.format()
    assert "int8" in text and f"checked on {report.int8_cpu}" in text
    policy = R.OnnxPolicy(path)
    assert policy.act(np.zeros(OBS_DIM, np.float32)).shape == (2,)


def _graph_nodes(path: Path) -> list[Any]:
    return list(onnx.load(str(path)).graph.node)


@pytest.mark.xdist_group("export_tiny_run")
def test_int8_export_refused_by_a_tight_bound_writes_nothing(
    tiny_run: Path, tmp_path: Path
) -> None:
    path = tmp_path / "policy.onnx"
    path.write_bytes(b"previous model")
    refused = r"int8 model refused, nothing written.*logit error.*checked on .*instruction set"
    with pytest.raises(X.ExportError, match=refused):
        X.export_onnx(tiny_run, path, int8=True, check_steps=5, max_logit_error=0.0)
    assert path.read_bytes() == b"previous model"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.onnx"]  # no temporary left


@pytest.mark.xdist_group("export_tiny_run")
def test_main_export_prints_the_report(
    tiny_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "out" / "p.onnx"
    assert X.main_export([str(tiny_run), "--onnx", str(path)]) == 0
    assert path.is_file() and f"wrote {path}" in capsys.readouterr().out
    assert X.main_export([str(tmp_path), "--onnx", str(path)]) == 1  # not a run directory
    assert "not a stigmax run" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------ builder
def test_runtime_constants_are_the_simulators() -> None:
    assert R.FEATURES == F.OBS_FEATURES
    np.testing.assert_allclose(R.RAY_ANGLES, F.RAY_ANGLES, atol=1e-7)
    env = stigmax.make("foraging-v0")
    p = R.SimParams.from_env(env)
    assert p == R.SimParams()  # the defaults are foraging-v0's
    assert p.patch_radius == 3  # antennae reach 0.6 m = 1.92 cells of 0.3125 m


def test_sample_antennae_is_field_sample_points() -> None:
    rng = np.random.default_rng(1)
    g, cell = 16, 0.5
    grid = rng.uniform(0, 2, (1, g, g)).astype(np.float32)
    pts = rng.uniform(-0.7, g * cell + 0.7, (200, 2))  # inside, at the edges and beyond
    want = np.asarray(field.sample_points(jnp.asarray(grid), jnp.asarray(pts, jnp.float32), cell))
    whole = R.PheromonePatch(0, 0, grid[0].astype(np.float64))
    got, missing = R.sample_antennae(whole, pts, cell, g)
    np.testing.assert_allclose(got, want[:, 0], atol=1e-5)
    assert missing == 0
    small = R.PheromonePatch.from_grid(grid[0], 4.0, 4.0, cell, 1)  # covers cells 7..9 only
    _, missing = R.sample_antennae(small, np.array([[0.3, 0.3]]), cell, g)
    assert missing == 4  # all four corners of a far point are outside the patch, read as 0


SMALL_ARENA = {
    "num_agents": 8,
    "arena_size": 8.0,
    "grid_size": 32,
    "num_food_sources": 2,
    "items_per_source": 8,
    "num_active_sources": 2,
    "food_min_distance": 2.2,
    "source_radius": 0.8,
    "nest_radius": 1.0,
    "nest_clearance": 0.4,
    "max_circle_obstacles": 2,
    "max_rect_obstacles": 1,
    "num_circle_obstacles": 2,
    "num_rect_obstacles": 1,
    "circle_min_radius": 0.3,
    "circle_max_radius": 0.5,
    "rect_min_length": 0.6,
    "rect_max_length": 1.0,
    "rect_min_width": 0.3,
    "rect_max_width": 0.5,
    "obstacle_gap": 0.3,
    "odometry_noise": 0.1,
    "max_steps": 100,
}


def tof_sensor(env: F.ForagingEnv, p: F.ForagingParams) -> Any:
    """``state -> (N, 5)`` distances along the rays: the simulator's ToF model, jitted once."""
    size = env.config.arena_size

    @jax.jit
    def scan(state: F.ForagingState) -> jax.Array:
        angles = state.heading[:, None] + jnp.asarray(F.RAY_ANGLES)[None]
        d_wall = raycast_walls(state.pos, angles, p.ray_range, size, size)
        return jnp.minimum(
            d_wall, raycast_obstacles(state.pos, angles, state.obstacles, p.ray_range)
        )

    return scan


def robot_inputs(
    state: F.ForagingState, env: F.ForagingEnv, p: F.ForagingParams, i: int, scans: np.ndarray
) -> dict[str, Any]:
    """What robot ``i``'s sensors, odometry and Mission Control would report in this state;
    ``scans`` are the ToF readings of all robots."""
    c = env.config
    pos = np.asarray(state.pos, np.float64)
    heading = np.asarray(state.heading, np.float64)
    x, y, h = pos[i, 0], pos[i, 1], heading[i]
    rays = scans[i]
    # Food detector: the nearest item on the ground, its bearing in the robot frame, the count.
    ground = np.asarray(state.item_status) == F.ON_GROUND
    vec = np.asarray(state.items, np.float64)[ground] - pos[i]
    dist = np.hypot(vec[:, 0], vec[:, 1])
    in_range = dist <= p.food_sense_radius
    food = None
    if in_range.any():
        k = int(np.argmin(dist))
        fx = math.cos(h) * vec[k, 0] + math.sin(h) * vec[k, 1]
        fy = -math.sin(h) * vec[k, 0] + math.cos(h) * vec[k, 1]
        food = R.FoodReading(math.atan2(fy, fx), float(dist[k]), int(in_range.sum()))
    # Mission Control: neighbours from its tracking, the patch of its pheromone grid.
    alive = np.asarray(state.alive)
    d_nb = np.hypot(*(pos - pos[i]).T)
    others = alive & (np.arange(len(pos)) != i) & (d_nb <= c.neighbour_radius) & alive[i]
    neighbours = R.NeighbourReading(
        int(others.sum()), float(d_nb[others].min()) if others.any() else None
    )
    cell = c.arena_size / c.grid_size
    radius = R.SimParams.from_env(env, p).patch_radius + 1
    patch = R.PheromonePatch.from_grid(np.asarray(state.pheromone[0]), x, y, cell, radius)
    odo = np.asarray(state.odo_pos, np.float64)[i]
    return {
        "pose": (odo[0], odo[1], h),  # the nest features come from odometry
        "carrying": int(state.carried[i]) >= 0,
        "food": food,
        "rays": list(rays),
        "neighbours": neighbours,
        "collided": bool(state.collided[i]),
        "v": float(state.lin_vel[i]),
        "omega": float(state.ang_vel[i]),
        "patch": patch,
        "field_position": (x, y),  # the virtual antennae read where the agent really is
    }


@pytest.fixture(scope="module")
def sim_rollout() -> SimpleNamespace:
    """Ten steps of the rules policy in a small, crowded arena (walls, obstacles and food within
    sensor range), from a state seeded with a pheromone landscape and food around the nest; each
    step's state and the env's own observation of it."""
    env = stigmax.make("foraging-v0", **SMALL_ARENA)
    p = env.default_params
    act = jax.jit(AntRulesPolicy(env).act)
    step = jax.jit(env.step_env)
    _, state = jax.jit(env.reset_env)(jax.random.key(0), p)
    rng = np.random.default_rng(1)
    grid = rng.uniform(0, 3, state.pheromone.shape) * np.asarray(state.open_cells)
    items = np.asarray(state.items).copy()
    items[:6] = np.asarray(state.nest) + rng.uniform(-2.5, 2.5, (6, 2))
    state = state.replace(
        pheromone=jnp.asarray(grid, jnp.float32), items=jnp.asarray(items, jnp.float32)
    )
    obs = state.last_obs
    steps = []
    for t in range(11):
        actions, _ = act(jax.random.key(10 + t), obs, ())
        obs, state, *_ = step(jax.random.key(20 + t), state, actions, p)
        steps.append((state, np.asarray(obs)))
    return SimpleNamespace(env=env, params=p, act=act, steps=steps)


def test_observation_builder_reproduces_the_simulator_observation(
    sim_rollout: SimpleNamespace,
) -> None:
    env, p = sim_rollout.env, sim_rollout.params
    builder = R.ObservationBuilder(R.SimParams.from_env(env, p))
    scan = tof_sensor(env, p)
    for t, (state, obs) in enumerate(sim_rollout.steps):
        scans = np.asarray(scan(state))
        for i in range(env.num_agents):
            got = builder.build(**robot_inputs(state, env, p, i, scans))
            np.testing.assert_allclose(got, obs[i], atol=1e-4, err_msg=f"agent {i}, step {t}")
    assert builder.missing_cells == 0
    # Every feature took a non-zero value somewhere, so the comparison covered all of them.
    seen = np.concatenate([obs for _, obs in sim_rollout.steps])
    idle = [F.OBS_FEATURES[j] for j in range(OBS_DIM) if not np.any(seen[:, j] != 0)]
    assert idle in ([], ["carrying"], ["collided"], ["carrying", "collided"])
    last = sim_rollout.steps[-1][0]
    assert not np.allclose(np.asarray(last.odo_pos), np.asarray(last.pos))  # odometry drifted


def test_scaled_params_give_the_same_observation() -> None:
    base = R.SimParams()
    small = base.scaled(0.1, dt=0.5)
    inputs = {
        "pose": (8.0, 11.0, 0.4),
        "food": R.FoodReading(0.3, 1.2, 4),
        "rays": [0.5, None, 2.0, 5.0, 2.9],
        "neighbours": R.NeighbourReading(3, 1.1),
        "v": 0.25,
        "omega": -0.35,
    }
    grid = np.random.default_rng(0).uniform(0, 2, (64, 64))
    full = R.ObservationBuilder(base).build(
        **inputs, patch=R.PheromonePatch.from_grid(grid, 8.0, 11.0, base.cell_size, 4)
    )
    scaled = {
        "pose": (0.8, 1.1, 0.4),
        "food": R.FoodReading(0.3, 0.12, 4),
        "rays": [0.05, None, 0.2, 0.5, 0.29],
        "neighbours": R.NeighbourReading(3, 0.11),
        "v": 0.025 / 0.5,  # m/s at dt = 0.5 s
        "omega": -0.35 / 0.5,
    }
    small_obs = R.ObservationBuilder(small).build(
        **scaled, patch=R.PheromonePatch.from_grid(grid, 0.8, 1.1, small.cell_size, 4)
    )
    np.testing.assert_allclose(small_obs, full, atol=1e-5)


# ------------------------------------------------------------------------------------------ policies
def test_rules_policy_picks_the_jax_rules_actions(sim_rollout: SimpleNamespace) -> None:
    act, n = sim_rollout.act, sim_rollout.env.num_agents
    rng = np.random.default_rng(0)
    batches = [obs for _, obs in sim_rollout.steps]
    for _ in range(30):  # and random observations, batched like the env's (no recompile)
        b = rng.uniform(-1, 1, (n, OBS_DIM)).astype(np.float32)
        b[:, 0] = rng.random(n) < 0.3
        b[:, 1:5] = rng.uniform(0, 0.2, (n, 4))
        batches.append(b)
    for t, batch in enumerate(batches):
        key = jax.random.key(1000 + t)
        want, _ = act(key, jnp.asarray(batch), ())
        u = np.asarray(jax.random.uniform(key, (n,)))  # the JAX policy's own draws
        got = R.rules_actions(batch, u, antenna_angle=float(sim_rollout.params.antenna_angle))
        np.testing.assert_array_equal(got, np.asarray(want), err_msg=f"batch {t}")
    robot = R.RulesPolicy(seed=3)
    assert robot.act(batches[-1][0]).shape == (2,)


# ------------------------------------------------------------------------------------------ motion
def test_action_to_wheels_gives_the_simulators_v_and_omega() -> None:
    p = F.ForagingParams()
    v_table = np.array([1.0, 1.0, 1.0, 0.0, 0.0]) * p.speed
    w_table = np.array([0.0, p.turn_rate, -p.turn_rate, p.sharp_turn, -p.sharp_turn])
    dt, wheel_base = 0.5, 0.1
    for move in range(5):
        for deposit in (0, 1):
            (left, right), lay = R.action_to_wheels(
                [move, deposit], p.speed, p.turn_rate, p.sharp_turn, wheel_base, dt
            )
            v, w = kinematics.wheels_to_unicycle(left, right, wheel_base)
            assert lay == bool(deposit)
            assert v * dt == pytest.approx(v_table[move]) and w * dt == pytest.approx(w_table[move])
            # Held for dt, the wheels drive the simulator's arc (same start pose, one step).
            x, y, h = integrate_pose(1.0, 2.0, 0.3, left, right, wheel_base, dt)
            pos, heading = kinematics.unicycle_step(
                jnp.array([[1.0, 2.0]]), jnp.array([0.3]), v_table[move], w_table[move], 1.0
            )
            np.testing.assert_allclose([x, y], np.asarray(pos)[0], atol=1e-6)
            assert h == pytest.approx(float(heading[0]), abs=1e-6)
    (left, right), _ = R.action_to_wheels([1, 0], 0.25, 0.35, 1.0, 0.1, 0.5, max_wheel_speed=0.3)
    assert max(abs(left), abs(right)) == pytest.approx(0.3)
    assert (right - left) / (left + right) == pytest.approx(0.35 * 0.1 / 0.25 / 2)  # same curve
    with pytest.raises(ValueError, match=r"move must be 0\.\.4"):
        R.action_to_wheels([5, 0], 0.25, 0.35, 1.0, 0.1, 0.5)


def test_odometry_integrates_encoder_ticks() -> None:
    odo = R.Odometry(wheel_base=0.1, wheel_radius=0.02, ticks_per_rev=360, pose=(1.0, 1.0, 0.0))
    per_metre = 360 / (2 * math.pi * 0.02)
    odo.update(2**31 - 100, 0)  # reference counts, next to the int32 wrap
    x, y, h = odo.update(2**31 - 100 + round(0.5 * per_metre) - 2**32, round(0.5 * per_metre))
    assert (x, y, h) == pytest.approx((1.5, 1.0, 0.0), abs=1e-3)
    quarter = (math.pi / 2) * 0.1 / 2  # each wheel's arc for a quarter turn in place
    base_l, base_r = odo._last
    x, y, h = odo.update(base_l - round(quarter * per_metre), base_r + round(quarter * per_metre))
    assert (x, y) == pytest.approx((1.5, 1.0), abs=1e-3) and h == pytest.approx(
        math.pi / 2, abs=0.01
    )


# ------------------------------------------------------------------------------------------ runtime
class FakeMission:
    def __init__(self, patch: Any) -> None:
        self._patch = patch
        self.deposits: list[tuple[float, float, float]] = []
        self.telemetry_log: list[tuple[float, ...]] = []

    def patch(self) -> Any:
        return self._patch

    def neighbours(self) -> R.NeighbourReading | None:
        return R.NeighbourReading(2, 0.15)

    def deposit(self, x: float, y: float, amount: float) -> None:
        self.deposits.append((x, y, amount))

    def telemetry(self, *args: Any) -> None:
        self.telemetry_log.append(args)


def test_runtime_step_reads_link_and_mission_and_commands_wheels() -> None:
    from stigmax.mission.messages import Patch

    params = R.SimParams().scaled(0.1, dt=0.5)  # a 2 m arena, nest at (1, 1)
    hello = {
        "t": "hello",
        "ang": [round(a, 6) for a in (math.pi / 2, *R.RAY_ANGLES[::-1])],  # extra ray, reversed
        "tpr": 360,
        "wr": 0.02,
        "wb": 0.1,
        "vmax": 0.3,
        "ms": 0,
    }
    per_m = 360 / (2 * math.pi * 0.02)
    tof = [0.1, 0.05, 2.0, 0.8, 0.25, 0.5]  # at 90, 60, 30, 0, -30, -60 deg
    state0 = {"t": "state", "enc_l": 0, "enc_r": 0, "tof": tof, "wd": True, "ms": 10}
    state1 = {**state0, "enc_l": round(0.05 * per_m), "enc_r": round(0.05 * per_m), "ms": 60}
    grid = np.zeros((64, 64))
    grid[28:37, 28:37] = 2.0
    mp = R.PheromonePatch.from_grid(grid, 1.0, 1.0, params.cell_size, 4)
    msg = Patch(tick=7, x0=mp.x0, y0=mp.y0, size=9, values=mp.values.ravel().tolist())
    link = SerialStub([[hello, state0], [], [state1]])
    mission = FakeMission(msg)
    runtime = R.RobotRuntime(
        R.RulesPolicy(seed=0),
        R.ObservationBuilder(params),
        link,
        mission,
        config=R.RuntimeConfig(tof_max_range=2.0, contact_distance=0.06),
        carrying_sensor=lambda: True,
    )
    first = runtime.step()
    assert first.acted and first.pose == pytest.approx((1.0, 1.0, 0.0))
    obs = first.obs
    # Rays in the simulator's order (-60..60): 0.5, 0.25, 0.8 (not the 0.1 extra ray), 2.0 = no
    # echo, 0.05; ray_range is 0.3 m.
    np.testing.assert_allclose(
        obs[13:18], [0.0, 1 - 0.25 / 0.3, 0.0, 0.0, 1 - 0.05 / 0.3], atol=1e-6
    )
    assert obs[20] == 1.0  # the 0.05 m reading is a new contact
    assert obs[0] == 1.0 and obs[12] == 1.0  # carrying, at the nest
    assert obs[18] == pytest.approx(0.2) and obs[19] == pytest.approx(1 - 0.15 / 0.2)
    assert np.all(obs[1:5] > 0.5)  # the pheromone blob under the robot
    want = R.ObservationBuilder(params).build(
        pose=(1.0, 1.0, 0.0),
        carrying=True,
        rays=[0.5, 0.25, 0.8, None, 0.05],
        neighbours=R.NeighbourReading(2, 0.15),
        collided=True,
        patch=mp,
    )
    np.testing.assert_allclose(obs, want)
    (left, right), lay = R.action_to_wheels(
        first.action, params.speed, params.turn_rate, params.sharp_turn, 0.1, params.dt, 0.3
    )
    assert link.commands == [(left, right)] and first.wheels == (left, right)
    assert lay and mission.deposits == [(1.0, 1.0, params.deposit_amount)]
    second = runtime.step()  # no new frame: the same telemetry, contact no longer new
    assert second.obs[20] == 0.0
    v, w = (left + right) / 2, (right - left) / 0.1
    assert second.obs[21] == pytest.approx(v * params.dt / params.speed)
    assert second.obs[22] == pytest.approx(w * params.dt / params.sharp_turn)
    third = runtime.step()  # the encoders moved both wheels 5 cm: straight ahead
    assert third.pose == pytest.approx((1.05, 1.0, 0.0), abs=1e-3)
    assert len(link.commands) == 3 and len(mission.telemetry_log) == 3


def test_runtime_without_telemetry_stops_the_wheels() -> None:
    link = SerialStub([])
    runtime = R.RobotRuntime(R.RulesPolicy(), R.ObservationBuilder(), link)
    result = runtime.step()
    assert not result.acted and link.commands == [(0.0, 0.0)]


class SimulatedEsp32Port:
    """A serial port wired straight into a hand-stepped :class:`SimulatedEsp32` (no pty, no
    thread): writes go through its MCU protocol, reads drain its output queue."""

    timeout = 0.0

    def __init__(self, sim: Any) -> None:
        self.sim = sim

    @property
    def in_waiting(self) -> int:
        return len(self.sim._tx)

    def write(self, data: bytes) -> int:
        with self.sim._lock:
            for frame in self.sim.protocol.feed(data):
                self.sim._queue(frame)
        return len(data)

    def read(self, size: int = 1) -> bytes:
        out = bytes(self.sim._tx[:size])
        del self.sim._tx[:size]
        return out


def test_runtime_drives_the_simulated_esp32_over_the_serial_link() -> None:
    from stigmax.robot.esp32_sim import SimulatedEsp32
    from stigmax.robot.serial_link import SerialLink

    params = R.SimParams().scaled(0.1, dt=0.1)  # 2 m arena, 0.25 m/s forward
    sim = SimulatedEsp32(arena=(2.0, 2.0), start_pose=(1.0, 1.0, 0.0), tof_range=2.0)
    link = SerialLink(SimulatedEsp32Port(sim), initial_seq=0)
    assert link.ping() and link.hello is not None  # the MCU answers a ping with its hello
    runtime = R.RobotRuntime(
        R.RulesPolicy(seed=0),
        R.ObservationBuilder(params),
        link,
        config=R.RuntimeConfig(tof_max_range=2.0, contact_distance=0.06),
    )
    ticks = round(params.dt * sim.physics_hz)
    for _ in range(20):
        for _ in range(ticks):
            sim.step()
        result = runtime.step()
        assert result.acted and result.acked
        assert sim.protocol.wheel_speeds == pytest.approx(result.wheels)
    for _ in range(ticks):  # let the last command run, then read the encoders once more
        sim.step()
    runtime.step()
    x, y, h = runtime.odometry.pose
    sx, sy, sh = sim.pose
    assert math.hypot(sx - 1.0, sy - 1.0) > 0.2  # it drove
    assert math.hypot(x - sx, y - sy) < 0.005 and abs(R._wrap(h - sh)) < 0.01


def test_convolutional_actors_are_refused_before_anything_is_built() -> None:
    cnn = Actor(num_actions=(5,), encoder="cnn", obs_shape=(2, 4, 4), hidden=8)
    with pytest.raises(X.ExportError, match="convolutional policies are not exportable yet"):
        X.actor_spec(cnn, 32)
    assert X.actor_spec(Actor(num_actions=(5,), hidden=8), 32).obs_dim == 32
