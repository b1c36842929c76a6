"""The urban-v0 controllers: the hierarchical composition, the priority planner's yielding, the
BDI agent's intentions, and the checks on the env they act in. Observations are built by hand
from the env's layout, so no env step is compiled here."""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stigmax
from stigmax.policies import Policy, make_policy
from stigmax.scenarios.urban.baselines import BDIAgent, PriorityPlanner, UrbanHierarchical
from stigmax.scenarios.urban.env import NUM_MSG, coarse_command, local_features, option_block

pytestmark = pytest.mark.xdist_group("urban")

N, M = 4, 2
ENV = stigmax.make("urban-v0", num_agents=N, waypoints_per_robot=M, num_vehicles=1)
L = ENV.local_dim
NAMES = {f: i for i, f in enumerate(local_features(M, ENV.config.num_rays))}
HOLD = M + 4


def blank_obs() -> np.ndarray:
    """Every robot at (21, 3) heading +x, its nearest waypoint straight ahead 10 m away, the other
    behind; nothing seen or heard."""
    obs = np.zeros((N, ENV.obs_dim), np.float32)
    obs[:, NAMES["x"]] = 21.0 / ENV.size
    obs[:, NAMES["y"]] = 3.0 / ENV.size
    obs[:, NAMES["heading_cos"]] = 1.0
    obs[:, NAMES["left"]] = 1.0  # both left
    obs[:, NAMES["waypoint_0_cos"]] = 1.0
    obs[:, NAMES["waypoint_0_near"]] = 1.0
    obs[:, NAMES["waypoint_0_far"]] = 10.0 / ENV.size
    obs[:, NAMES["waypoint_1_cos"]] = -1.0  # the second-nearest is behind
    obs[:, NAMES["waypoint_1_near"]] = 1.0
    obs[:, NAMES["waypoint_1_far"]] = 20.0 / ENV.size
    obs[:, L - 2 : L] = [1.0, 0.0]  # the suggested command: straight on
    return obs


def hear(obs: np.ndarray, i: int, j: int, pos: tuple[float, float], left: float = 0.5) -> None:
    """Robot i receives robot j's message placing j at ``pos`` with ``left`` waypoints left."""
    obs[j, L : L + NUM_MSG] = [pos[0] / ENV.size, pos[1] / ENV.size, 1.0, 0.0, 0.5, left]
    obs[i, L + NUM_MSG + j] = 1.0


class Fixed(Policy):
    """A stub module returning fixed actions and recording what it was given."""

    def __init__(self, env: Any, actions: Any) -> None:
        super().__init__(env)
        self.actions = jnp.asarray(actions)
        self.seen: list[Any] = []

    def act(self, key: Any, obs: Any, carry: Any) -> tuple[Any, Any]:
        self.seen.append(obs)
        return self.actions, carry


KEY = jax.random.PRNGKey(0)


def test_hierarchical_policy_composes_coarse_option_and_refinement() -> None:
    obs = blank_obs()
    local = jnp.asarray(obs[:, :L])
    options = jnp.array([0, 1, HOLD, 0])
    coarse = Fixed(ENV, options)
    # Without refinement: exactly the coarse command of each robot's option.
    alone = UrbanHierarchical(ENV, coarse)
    act, _ = alone.act(KEY, jnp.asarray(obs), alone.init_carry(N))
    want = coarse_command(option_block(local, M), options)
    np.testing.assert_allclose(act, want, atol=1e-6)
    np.testing.assert_allclose(act[0], [1.0, 0.0], atol=1e-6)  # ahead: full speed
    np.testing.assert_allclose(act[1], [0.0, 1.0], atol=1e-6)  # behind: turn on the spot
    np.testing.assert_allclose(act[2], [0.0, 0.0])  # hold
    # With refinement: clip(coarse + refine_scale * delta); the module reads the local block with
    # the coarse command in place of the suggested one.
    delta = jnp.array([[-1.0, 0.5], [1.0, 1.0], [0.4, -0.4], [0.0, 0.0]])
    refine = Fixed(ENV, delta)
    both = UrbanHierarchical(ENV, coarse, refine)
    act, _ = both.act(KEY, jnp.asarray(obs), both.init_carry(N))
    scale = float(ENV.default_params.refine_scale)
    np.testing.assert_allclose(act, np.clip(np.asarray(want) + scale * np.asarray(delta), -1, 1))
    given = np.asarray(refine.seen[-1])
    assert given.shape == (N, L)
    np.testing.assert_array_equal(given[:, : L - 2], obs[:, : L - 2])
    np.testing.assert_allclose(given[:, L - 2 :], want, atol=1e-6)


def test_nearest_option_with_zero_refinement_is_the_suggested_command() -> None:
    obs = jnp.asarray(blank_obs())
    nearest = make_policy("urban_nearest", ENV)
    composed = make_policy(
        "urban_hier",
        ENV,
        coarse=make_policy("urban_nearest_option", ENV),
        refine=Fixed(ENV, jnp.zeros((N, 2))),
    )
    a, _ = nearest.act(KEY, obs, None)
    b, _ = composed.act(KEY, obs, composed.init_carry(N))
    np.testing.assert_allclose(a, b, atol=1e-6)
    np.testing.assert_allclose(a, np.tile([1.0, 0.0], (N, 1)))


def test_hierarchical_policy_reads_a_learned_coarse_module_raw() -> None:
    """A trained coarse module (a categorical head, trained in coarse mode) gives options through
    act_raw, not the command-mode env's Box conversion."""
    from stigmax.nets import Actor
    from stigmax.policies.learned import LearnedPolicy

    actor = Actor(num_actions=(M + 5,), hidden=8, mlp_layers=1, recurrent=False, layer_norm=False)
    obs = jnp.asarray(blank_obs())
    params = actor.init(KEY, actor.initialize_carry(N), obs[None], jnp.zeros((1, N), bool))
    coarse = LearnedPolicy(ENV, actor, params)
    hier = UrbanHierarchical(ENV, coarse)
    option, _ = hier.options(KEY, obs, hier.init_carry(N)[0])
    _, dist = actor.apply(
        params, actor.initialize_carry(N), obs, jnp.zeros((N,), bool), method="step"
    )
    np.testing.assert_array_equal(option, np.asarray(dist.mode())[:, 0])
    act, _ = hier.act(KEY, obs, hier.init_carry(N))
    np.testing.assert_allclose(act, coarse_command(option_block(obs[:, :L], M), option))


def test_priority_planner_yields_only_to_busy_higher_priority_robots_ahead() -> None:
    planner = PriorityPlanner(ENV)
    obs = blank_obs()
    hear(obs, 1, 0, (22.5, 3.0))  # robot 0 (higher priority) 1.5 m ahead of robot 1: yield
    hear(obs, 2, 3, (22.5, 3.0))  # robot 3 (lower priority) ahead of robot 2: go on
    act, _ = planner.act(KEY, jnp.asarray(obs), None)
    assert float(act[1, 0]) == 0.0
    assert float(act[2, 0]) == pytest.approx(1.0)
    assert float(act[0, 0]) == pytest.approx(1.0)  # heard nothing
    # A parked robot (no waypoints left) or one behind is passed; a message not delivered is unseen.
    for pos, left in (((22.5, 3.0), 0.0), ((19.5, 3.0), 0.5)):
        obs = blank_obs()
        hear(obs, 1, 0, pos, left)
        act, _ = planner.act(KEY, jnp.asarray(obs), None)
        assert float(act[1, 0]) == pytest.approx(1.0)
    obs = blank_obs()
    hear(obs, 1, 0, (22.5, 3.0))
    obs[1, L + NUM_MSG + 0] = 0.0
    act, _ = planner.act(KEY, jnp.asarray(obs), None)
    assert float(act[1, 0]) == pytest.approx(1.0)


def test_bdi_agent_avoids_replans_after_a_stall_and_holds_when_done() -> None:
    bdi = BDIAgent(ENV, stall_steps=3, replan_steps=2)
    carry = bdi.init_carry(N)
    obs = blank_obs()
    lidar = NAMES["lidar_0"]
    rays = ENV.config.num_rays
    rng = float(ENV.default_params.lidar_range)
    obs[:, lidar : lidar + rays] = 0.0  # nothing within range
    obs[1, lidar] = 1.0 - 0.7 / rng  # robot 1: something 0.7 m straight ahead (caution)
    obs[1, lidar + 2] = 1.0 - 0.5 / rng  # and on its left side: turn right
    obs[2, lidar] = 1.0 - 0.2 / rng  # robot 2: 0.2 m ahead (danger): stop
    obs[3, NAMES["left"]] = 0.0  # robot 3: every waypoint reached
    obs[3, 8 : 8 + 4 * M] = 0.0
    act, carry = bdi.act(KEY, jnp.asarray(obs), carry)
    assert float(act[0, 0]) == pytest.approx(bdi.cruise) and float(act[0, 1]) == 0.0
    assert 0.0 < float(act[1, 0]) < bdi.cruise and float(act[1, 1]) == -1.0
    assert float(act[2, 0]) == 0.0
    np.testing.assert_allclose(act[3], [0.0, 0.0])
    # Robot 0 makes no progress (the geodesic length stays 10 m): after stall_steps it re-plans
    # to the second-nearest waypoint (behind it: it turns), then returns to the nearest.
    intentions, turning = [], []
    for _ in range(6):
        act, carry = bdi.act(KEY, jnp.asarray(obs), carry)
        intentions.append(int(carry.intention[0]))
        turning.append(float(act[0, 0]) == 0.0 and abs(float(act[0, 1])) == 1.0)
    assert intentions == [0, 0, 1, 1, 0, 0]
    assert turning == [False, False, True, True, False, False]
    obs_progress = obs.copy()
    obs_progress[0, NAMES["waypoint_0_far"]] = 5.0 / ENV.size  # 5 m closer: progress
    _, c2 = bdi.act(KEY, jnp.asarray(obs_progress), carry)
    assert int(c2.since[0]) == 0


def test_urban_policies_refuse_other_envs_and_modes() -> None:
    other = stigmax.make("boxes-v0", num_agents=2)
    with pytest.raises(ValueError, match="urban_planner acts in urban-v0 only"):
        make_policy("urban_planner", other)
    coarse_env = stigmax.make("urban-v0", num_agents=N, action_mode="coarse")
    with pytest.raises(ValueError, match=r"'command' action mode; .*action_mode = 'coarse'"):
        make_policy("urban_bdi", coarse_env)
    silent = stigmax.make("urban-v0", num_agents=N, graph_obs=False)
    with pytest.raises(ValueError, match="needs graph_obs = true"):
        make_policy("urban_planner", silent)
    with pytest.raises(ValueError, match="urban_hier coarse = 'nope' is not allowed"):
        make_policy("urban_hier", ENV, coarse="nope")


def test_scripted_controllers_reach_waypoints_random_does_not() -> None:
    """End to end in a small block: the planner reaches most waypoints, random almost none."""
    from fast_jit import fast_jit
    from stigmax.evaluation.rollout import make_evaluate

    env = stigmax.make("urban-v0", num_agents=N, waypoints_per_robot=M, max_steps=240)
    reached = {}
    for name in ("urban_planner", "random"):
        evaluate = fast_jit(make_evaluate(env, make_policy(name, env), 4, 240))
        metrics = evaluate(jax.random.PRNGKey(3), env.default_params)
        reached[name] = float(np.mean(np.asarray(metrics["waypoints_reached"])))
    assert reached["urban_planner"] > 0.6 > 0.2 > reached["random"]
    assert math.isfinite(reached["urban_planner"])
