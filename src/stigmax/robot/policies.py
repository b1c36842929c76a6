"""Policies that run on one robot without JAX: an ONNX export and the scripted ant rules.

:class:`OnnxPolicy` runs a :func:`stigmax.export.export_onnx` model with onnxruntime (imported when
one is made), keeping its recurrent state; :func:`rules_actions` / :class:`RulesPolicy` are
``stigmax.scenarios.foraging.baselines.AntRulesPolicy`` ported line by line to numpy.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Protocol

import numpy as np

from stigmax.robot.motion import FORWARD, ROTATE_LEFT, ROTATE_RIGHT, VEER_LEFT, VEER_RIGHT
from stigmax.robot.observation import _F
from stigmax.robot.sim_params import SimParams

__all__ = ["OnnxPolicy", "RobotPolicy", "RulesPolicy", "rules_actions"]


class RobotPolicy(Protocol):
    """A policy for one robot: one observation in, one action out, memory kept inside."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The action ``(move, deposit)`` int64 for observation ``(23,)``."""
        ...

    def reset(self) -> None:
        """Forgets the episode (a new episode starts with the next :meth:`act`)."""
        ...


class OnnxPolicy:
    """A policy exported by :func:`stigmax.export.export_onnx`, run with onnxruntime.

    Keeps the GRU state between calls (``h_out`` fed back as ``h_in``); :meth:`reset` zeroes it,
    as the simulator does at an episode start. Greedy: the model's ``actions`` output (int64
    sub-actions; float32 Box actions, already clipped, for a continuous-action export, which has
    no logits).

    Args:
        path: the ``.onnx`` file.
        threads: onnxruntime intra-op threads (1: the control loop's own core).
    """

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map
        self.obs_dim = int(meta.get("obs_dim", self.session.get_inputs()[0].shape[1]))
        self.hidden = int(meta.get("hidden", self.session.get_inputs()[1].shape[1]))
        self.continuous = "action_head" in meta
        """Whether the model outputs a Box action (a DDPG, SAC or Gaussian MAPPO export)."""
        self.nvec = (
            ()
            if self.continuous
            else tuple(int(n) for n in meta.get("action_nvec", "5,2").split(","))
        )
        self.h = np.zeros((1, self.hidden), np.float32)
        self.logits: np.ndarray | None = None
        raw = meta.get("sim_params")
        self.sim_params: SimParams | None = (
            SimParams.from_dict(json.loads(raw)) if raw is not None else None
        )
        """The training env's constants (unscaled, dt 1), if the export recorded them."""

    def reset(self) -> None:
        """Zeroes the hidden state."""
        self.h = np.zeros((1, self.hidden), np.float32)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Greedy action for one observation; advances the hidden state. Keeps :attr:`logits`."""
        x = np.asarray(obs, np.float32).reshape(1, self.obs_dim)
        if self.continuous:
            h, actions = self.session.run(["h_out", "actions"], {"obs": x, "h_in": self.h})
            self.h = h
            return actions[0]
        logits, h, actions = self.session.run(
            ["logits", "h_out", "actions"], {"obs": x, "h_in": self.h}
        )
        self.h, self.logits = h, logits[0]
        return actions[0].astype(np.int64)


def _steer(bearing: np.ndarray, fine: float = 0.15, coarse: float = 1.0) -> np.ndarray:
    return np.where(
        np.abs(bearing) < fine,
        FORWARD,
        np.where(
            bearing > 0,
            np.where(bearing > coarse, ROTATE_LEFT, VEER_LEFT),
            np.where(bearing < -coarse, ROTATE_RIGHT, VEER_RIGHT),
        ),
    ).astype(np.int64)


def rules_actions(
    obs: np.ndarray,
    u: np.ndarray,
    *,
    antenna_angle: float = 0.6,
    avoid_distance: float = 0.7,
    trail_threshold: float = 0.02,
    outward_weight: float = 2.0,
    wander_turn: float = 0.3,
) -> np.ndarray:
    """The ant rules of ``stigmax.scenarios.foraging.baselines.AntRulesPolicy`` in numpy, ``(N, 2)`` int64.

    A line-by-line port (float32 like the JAX original), so that a robot needs no JAX.
    ``u (N,)`` are the uniform draws of the random walk, passed in so tests can feed the JAX
    policy's own draws; see that module for the rules themselves.
    """
    obs = np.asarray(obs, np.float32)
    u = np.asarray(u, np.float32)
    f32 = np.float32
    carrying = obs[:, _F["carrying"]] > 0.5
    nest_bearing = np.arctan2(obs[:, _F["nest_bearing_sin"]], obs[:, _F["nest_bearing_cos"]])
    food_seen = obs[:, _F["food_proximity"]] > 0.0
    food_bearing = np.arctan2(obs[:, _F["food_bearing_sin"]], obs[:, _F["food_bearing_cos"]])

    pher = obs[:, 1:4]
    antenna_dirs = np.array([antenna_angle, 0.0, -antenna_angle], np.float32)
    outward = nest_bearing + f32(np.pi)
    facing_out = np.cos(outward) > 0.0
    weight = f32(1.0) + f32(outward_weight) * np.cos(antenna_dirs[None, :] - outward[:, None])
    best = np.argmax(pher * np.maximum(weight, f32(0.0)), axis=1)
    on_trail = np.max(pher, axis=1) > trail_threshold
    trail_bearing = np.where(
        facing_out, antenna_dirs[best], np.arctan2(np.sin(outward), np.cos(outward))
    )

    wander = np.where(
        u < wander_turn / 2, VEER_LEFT, np.where(u < wander_turn, VEER_RIGHT, FORWARD)
    ).astype(np.int64)
    move = np.where(
        carrying,
        _steer(nest_bearing),
        np.where(
            food_seen, _steer(food_bearing), np.where(on_trail, _steer(trail_bearing), wander)
        ),
    )
    rays = obs[:, 13:18]
    blocked = np.max(rays[:, 1:4], axis=1) > f32(1.0) - f32(avoid_distance)
    right_load = rays[:, 0] + rays[:, 1]
    left_load = rays[:, 3] + rays[:, 4]
    avoid = np.where(left_load < right_load, ROTATE_LEFT, ROTATE_RIGHT)
    move = np.where(blocked, avoid, move)
    return np.stack([move, carrying.astype(np.int64)], axis=1).astype(np.int64)


class RulesPolicy:
    """The scripted ant rules on one robot (numpy, no JAX): :func:`rules_actions` with its own
    random-walk generator.

    Args:
        antenna_angle: the side antennae's angle (``SimParams.antenna_angle``).
        seed: seeds the random walk.
        **rules: ``avoid_distance``, ``trail_threshold``, ``outward_weight``, ``wander_turn``.
    """

    def __init__(self, antenna_angle: float = 0.6, seed: int = 0, **rules: float) -> None:
        self.antenna_angle = float(antenna_angle)
        self.rules = dict(rules)
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        """Nothing to forget: the rules are memoryless (the random walk keeps its generator)."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The action ``(move, deposit)`` for one observation."""
        u = self.rng.random(1, np.float32)
        x = np.asarray(obs, np.float32).reshape(1, -1)
        return rules_actions(x, u, antenna_angle=self.antenna_angle, **self.rules)[0]
