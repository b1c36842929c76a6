"""ONNX export of continuous-action (Box) actors: DDPG's deterministic tanh actor, the Gaussian
MAPPO/IPPO actor's mean and SAC's tanh of the mean. flax (the evaluation policy) == numpy == ONNX,
actions inside the Box, the int8 gate, and the refusals that remain."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import onnx  # noqa: F401  (hard dependencies: missing, the suite fails here)
import onnxruntime  # noqa: F401
import pytest

from stigmax import export as X
from stigmax.algos.ddpg import DeterministicActor, ddpg_policy
from stigmax.algos.sac import SquashedGaussianActor, sac_policy
from stigmax.core.spaces import Box
from stigmax.export import verify as V
from stigmax.nets import Actor
from stigmax.policies.learned import LearnedPolicy
from toy_envs import ReachEnv

OBS_DIM = 3  # ReachEnv: offset to the target (2) and the elapsed fraction
LOW, HIGH = (-1.0, -1.0), (1.0, 1.0)  # ReachEnv's Box(-1, 1, (2,))


def randomized(params: Any, seed: int, scale: float = 0.7) -> Any:
    """Every parameter random (not the init's zero biases and tiny heads), so every term of the
    forward pass, the rescaling and the clipping show in the comparison."""
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    leaves = [
        scale * jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves, strict=True)
    ]
    return jax.tree_util.tree_unflatten(tree, leaves)


def init_params(actor: Any, seed: int = 0) -> Any:
    params = actor.init(
        jax.random.key(seed),
        actor.initialize_carry(1),
        jnp.zeros((1, OBS_DIM)),
        jnp.zeros((1,), bool),
        method="step",
    )
    return randomized(params, seed + 1)


def ddpg_case(layer_norm: bool) -> tuple[Any, Any, Any]:
    """A random DDPG actor on ReachEnv and its evaluation policy (``ddpg_policy``, noise-free)."""
    env = ReachEnv(num_agents=4)
    config = {"hidden": "16,8", "layer_norm": layer_norm}
    policy = ddpg_policy(env, None, config)
    actor = policy.actor
    assert isinstance(actor, DeterministicActor)
    params = init_params(actor)
    return env, actor, ddpg_policy(env, params, config)


def sac_case() -> tuple[Any, Any, Any]:
    env = ReachEnv(num_agents=4)
    config = {"hidden": "16,8", "activation": "tanh"}
    actor = sac_policy(env, None, config).actor
    assert isinstance(actor, SquashedGaussianActor)
    params = init_params(actor, seed=3)
    return env, actor, sac_policy(env, params, config)


def gaussian_case(recurrent: bool, activation: str) -> tuple[Any, Any, Any]:
    """A random Gaussian MAPPO actor on ReachEnv and the greedy evaluation policy (clipped mean)."""
    env = ReachEnv(num_agents=4)
    actor = Actor(
        continuous_dim=2, hidden=16, recurrent=recurrent, layer_norm=True, activation=activation
    )
    params = init_params(actor, seed=5)
    return env, actor, LearnedPolicy(env, actor, params, deterministic=True)


CASES = {
    "ddpg": lambda: ddpg_case(False),
    "ddpg-layernorm": lambda: ddpg_case(True),
    "sac": sac_case,
    "gaussian-gru": lambda: gaussian_case(True, "relu"),
    "gaussian-ff": lambda: gaussian_case(False, "gelu"),
}


# ------------------------------------------------------------------------------------------ graph
@pytest.mark.parametrize("case", sorted(CASES))
def test_onnx_numpy_and_the_evaluation_policy_agree(case: str) -> None:
    env, actor, policy = CASES[case]()
    spec = X.actor_spec(actor, OBS_DIM, env.action_space())
    assert spec.continuous and spec.action_dim == 2 and (spec.low, spec.high) == (LOW, HIGH)
    params_np = jax.tree_util.tree_map(np.asarray, policy.params)
    model = X.build_onnx_model(spec, params_np)
    sess = X.session(model)
    assert [o.name for o in sess.get_outputs()] == ["actions", "h_out"]
    meta = sess.get_modelmeta().custom_metadata_map
    assert meta["action_head"] == spec.head and meta["action_low"] == "-1.0,-1.0"
    act = jax.jit(policy.act)
    rng = np.random.default_rng(0)
    n = 6
    h_f = np.asarray(policy.init_carry(n))
    h_n, h_o = h_f.copy(), h_f.copy()
    clipped = 0
    for t in range(15):  # wide observations: many actions saturate at the bounds
        obs = (3.0 * rng.standard_normal((n, OBS_DIM))).astype(np.float32)
        a_f, h_f = (np.asarray(a) for a in act(jax.random.key(t), obs, h_f))
        a_n, h_n = X.numpy_action(spec, params_np, obs, h_n)
        a_o, h_o = sess.run(["actions", "h_out"], {"obs": obs, "h_in": h_o})
        assert a_o.dtype == np.float32 and a_o.shape == (n, 2)
        np.testing.assert_allclose(a_n, a_f, atol=1e-4, err_msg=f"numpy, step {t}")
        np.testing.assert_allclose(a_o, a_f, atol=1e-4, err_msg=f"onnx, step {t}")
        np.testing.assert_allclose(h_o, h_f, atol=1e-4, err_msg=f"onnx state, step {t}")
        assert np.all(a_o >= -1.0) and np.all(a_o <= 1.0)
        clipped += int(np.sum(np.abs(a_o) >= 1.0 - 1e-6))
    assert h_f.shape == (n, 16 if spec.recurrent else 0)
    if spec.head == "gaussian":
        assert clipped > 0  # the clip to the Box was exercised
    # The export's own float check agrees (what export_onnx gates on).
    assert V.check_float(sess, spec, actor, policy.params, seed=0) <= 1e-4


def test_tanh_head_is_rescaled_onto_asymmetric_bounds() -> None:
    low, high = (-2.0, 0.0, 10.0), (1.0, 0.5, 10.5)
    actor = DeterministicActor(action_dim=3, low=low, high=high, hidden=(8,))
    params = init_params(actor)
    spec = X.actor_spec(actor, OBS_DIM)
    assert spec.widths == (8,) and spec.hidden == 8 and spec.state_size == 0
    sess = X.session(X.build_onnx_model(spec, jax.tree_util.tree_map(np.asarray, params)))
    obs = (5.0 * np.random.default_rng(1).standard_normal((200, OBS_DIM))).astype(np.float32)
    a_o, _ = sess.run(["actions", "h_out"], {"obs": obs, "h_in": np.zeros((200, 0), np.float32)})
    want = actor.apply(params, obs, method="dist").mode()
    np.testing.assert_allclose(a_o, np.asarray(want), atol=1e-5)
    assert np.all(a_o >= np.array(low)) and np.all(a_o <= np.array(high))
    assert np.ptp(a_o, axis=0).min() > 0.2  # spread over the bounds, not stuck at the center


def test_gaussian_actor_over_an_unbounded_or_2d_box() -> None:
    actor = Actor(continuous_dim=4, hidden=8, recurrent=False, layer_norm=False)
    params = init_params(actor)
    unbounded = X.actor_spec(actor, OBS_DIM, Box(-np.inf, np.inf, (2, 2)))
    assert unbounded.action_shape == (2, 2) and unbounded.action_dim == 4
    sess = X.session(X.build_onnx_model(unbounded, jax.tree_util.tree_map(np.asarray, params)))
    obs = np.random.default_rng(2).standard_normal((5, OBS_DIM)).astype(np.float32)
    a_o, _ = sess.run(["actions", "h_out"], {"obs": obs, "h_in": np.zeros((5, 0), np.float32)})
    _, dist = actor.apply(params, actor.initialize_carry(5), obs, jnp.zeros(5, bool), method="step")
    np.testing.assert_allclose(a_o, np.asarray(dist.mean), atol=1e-5)  # no clipping


def test_time_per_robot_runs_the_continuous_models() -> None:
    _, actor, policy = gaussian_case(True, "relu")
    spec = X.actor_spec(actor, OBS_DIM, Box(-1.0, 1.0, (2,)))
    sess = X.session(X.build_onnx_model(spec, jax.tree_util.tree_map(np.asarray, policy.params)))
    assert 0.0 < X.time_per_robot(sess, OBS_DIM, spec.state_size, repeats=20) < 0.05


# ------------------------------------------------------------------------------------------ refusals
def test_remaining_refusals_are_clear() -> None:
    gaussian = Actor(continuous_dim=2, hidden=8)
    with pytest.raises(X.ExportError, match=r"needs the env's Box action space for its bounds"):
        X.actor_spec(gaussian, OBS_DIM)  # no bounds to clip the mean to
    with pytest.raises(X.ExportError, match=r"Gaussian head has 2 action dimensions.*has 3"):
        X.actor_spec(gaussian, OBS_DIM, Box(-1.0, 1.0, (3,)))
    with pytest.raises(X.ExportError, match=r"actors of class Dense are not exportable"):
        X.actor_spec(nn.Dense(3), OBS_DIM)
    cnn = Actor(continuous_dim=2, encoder="cnn", obs_shape=(2, 4, 4), hidden=8)
    with pytest.raises(X.ExportError, match="convolutional policies are not exportable yet"):
        X.actor_spec(cnn, 32, Box(-1.0, 1.0, (2,)))
    with pytest.raises(ValueError, match="not actor parameters"):
        X.numpy_forward({"params": {"Dense_0": {}}}, np.zeros((1, 3)), np.zeros((1, 0)))


# ------------------------------------------------------------------------------------------ runs
# The DDPG run is conftest's session-wide ``ddpg_run`` (shared with test_ddpg, trained once per
# worker); a trained Gaussian MAPPO run is exported end to end by
# tests/test_train.py::test_continuous_run_trains_loads_greedily_and_exports.
@pytest.mark.xdist_group("ddpg_run")
def test_run_exports_float_and_int8(ddpg_run: Path, reach_env: str, tmp_path: Path) -> None:
    import stigmax
    from stigmax.training import load_run

    run = ddpg_run
    path = tmp_path / "policy.onnx"
    report = X.export_onnx(run, path)
    assert path.stat().st_size == report.float_bytes and report.float_max_error <= 1e-5
    assert report.float_us > 0 and report.spec.head == "tanh"
    assert "Box 2" in report.format()
    # The exported model acts as the loaded run's evaluation policy over a rollout.
    setup, _ = load_run(run)
    policy = stigmax.load_policy(run)
    env = setup.env
    sess = X.session(path)
    act = jax.jit(policy.act)
    obs, state = jax.jit(env.reset)(jax.random.key(4))
    env_step = jax.jit(env.step)
    h_f = np.asarray(policy.init_carry(env.num_agents))
    h_o = h_f.copy()
    for t in range(8):
        a_f, h_f = (np.asarray(a) for a in act(jax.random.key(t), obs, h_f))
        a_o, h_o = sess.run(["actions", "h_out"], {"obs": np.asarray(obs), "h_in": h_o})
        np.testing.assert_allclose(a_o, a_f, atol=1e-4, err_msg=f"step {t}")
        np.testing.assert_allclose(h_o, h_f, atol=1e-4, err_msg=f"state, step {t}")
        assert np.all(np.abs(a_o) <= 1.0)
        obs, state, *_ = env_step(jax.random.key(50 + t), state, jnp.asarray(a_o))

    from stigmax.robot.runtime import OnnxPolicy

    robot = OnnxPolicy(path)  # one agent per call, its own state, as on a robot
    assert robot.continuous and robot.nvec == ()
    first = robot.act(np.asarray(obs)[0])
    assert first.dtype == np.float32 and first.shape == (2,) and np.all(np.abs(first) <= 1.0)

    q_path = tmp_path / "policy_int8.onnx"
    q = X.export_onnx(run, q_path, int8=True, check_steps=12)
    assert q.int8 and q_path.stat().st_size == q.int8_bytes > 0 and q.int8_us > 0
    assert q.agent_steps == 12 * env.num_agents and q.action_disagreement is None
    assert 0.0 <= q.relative_action_error <= X.MAX_ACTION_ERROR == q.action_error_bound
    assert q.max_action_error == pytest.approx(q.relative_action_error * 2.0)  # Box width 2
    assert "of the Box width" in q.format()
    q_sess = X.session(q_path)
    q_meta = q_sess.get_modelmeta().custom_metadata_map
    assert "int8" in q_meta["quantization"] and q_meta["int8_check_cpu"] == q.int8_cpu
    assert q_meta["quantization_options"] == X.QUANT_OPTIONS.metadata() == q.quantization
    a_q, _ = q_sess.run(
        ["actions", "h_out"],
        {
            "obs": np.zeros((1, OBS_DIM), np.float32),
            "h_in": np.zeros((1, q.spec.state_size), np.float32),
        },
    )
    assert a_q.shape == (1, 2) and np.all(np.abs(a_q) <= 1.0)


@pytest.mark.xdist_group("ddpg_run")
def test_int8_refused_by_a_tight_bound_writes_nothing(
    ddpg_run: Path, reach_env: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "policy.onnx"
    path.write_bytes(b"previous model")
    with pytest.raises(X.ExportError, match=r"int8 model refused, nothing written.*Box width"):
        X.export_onnx(ddpg_run, path, int8=True, check_steps=4, max_action_error=0.0)
    assert path.read_bytes() == b"previous model"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.onnx"]
    argv = [str(ddpg_run), "--onnx", str(path), "--int8", "--check-steps", "3"]
    assert X.main_export([*argv, "--max-action-error", "0"]) == 1
    assert "int8 model refused" in capsys.readouterr().err
    assert X.main_export(argv) == 0 and "tanh Box 2" in capsys.readouterr().out
