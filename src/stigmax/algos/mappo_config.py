"""MAPPO/IPPO hyper-parameters: :class:`MAPPOConfig` (every default documented) and its builder."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax

from stigmax.core import params as P
from stigmax.nets import (
    DEFAULT_CNN_CHANNELS,
    ENCODERS,
    LOG_STD_INIT,
    LOG_STD_MAX,
    LOG_STD_MIN,
)

Array = jax.Array
PyTree = Any


# ------------------------------------------------------------------------------------------ config
@dataclasses.dataclass(frozen=True)
class MAPPOConfig:
    """Hyper-parameters. Defaults follow the MAPPO reference (``shared/MAPPO_NOTES.md``) except where a
    field's doc says otherwise; every one is validated by :func:`make_config`."""

    num_envs: int = P.param(32, lo=1, hi=1 << 16, doc="Parallel environments.")
    rollout_len: int = P.param(
        40, lo=1, hi=100_000, doc="Steps per environment per update (T); a multiple of chunk_len."
    )
    total_env_steps: int = P.param(
        1_000_000, lo=1, hi=1 << 40, doc="Environment steps to train (summed over environments)."
    )
    epochs: int = P.param(5, lo=1, hi=100, doc="PPO epochs per update (reference: 5-15).")
    num_minibatches: int = P.param(
        1, lo=1, hi=4096, doc="Mini-batches per epoch; the reference uses 1 (one large batch)."
    )
    chunk_len: int = P.param(10, lo=1, hi=100_000, doc="BPTT chunk length (reference: 10).")
    gamma: float = P.param(0.99, lo=0.0, hi=1.0, doc="Discount.")
    gae_lambda: float = P.param(0.95, lo=0.0, hi=1.0, doc="GAE lambda.")
    actor_lr: float = P.param(5e-4, lo=0.0, hi=1.0, doc="Actor Adam learning rate.")
    critic_lr: float = P.param(5e-4, lo=0.0, hi=1.0, doc="Critic Adam learning rate.")
    anneal_lr: bool = P.param(False, doc="Linearly anneal both learning rates to 0.")
    adam_eps: float = P.param(1e-5, lo=0.0, hi=1.0, doc="Adam epsilon.")
    max_grad_norm: float = P.param(10.0, lo=0.0, hi=1e6, doc="Global gradient-norm clip.")
    clip_eps: float = P.param(0.2, lo=0.0, hi=1.0, doc="PPO ratio clip.")
    value_clip: float = P.param(0.2, lo=0.0, hi=1e6, doc="Value clip around the old value.")
    huber_delta: float = P.param(10.0, lo=0.0, hi=1e6, doc="Huber delta of the value loss.")
    ent_coef: float = P.param(
        0.01,
        lo=0.0,
        hi=10.0,
        doc="Entropy bonus coefficient. For Box actions the (differential) entropy is "
        "sum(log_std) + const, so the bonus pushes every log-std up by the same force; 0 is common.",
    )
    ent_schedule: str = P.param(
        "constant",
        choices=("constant", "linear"),
        doc="constant = ent_coef throughout; linear = from ent_coef down (or up) to ent_coef_final "
        "over the first ent_anneal_fraction of the updates, then ent_coef_final.",
    )
    ent_coef_final: float = P.param(
        0.0, lo=0.0, hi=10.0, doc="ent_schedule=linear only: the entropy coefficient it ends at."
    )
    ent_anneal_fraction: float = P.param(
        1.0,
        lo=0.0,
        hi=1.0,
        doc="ent_schedule=linear only: the share of the updates over which ent_coef moves to "
        "ent_coef_final (0 = ent_coef_final from the start).",
    )
    vf_coef: float = P.param(1.0, lo=0.0, hi=100.0, doc="Value loss coefficient.")
    kl_coef: float = P.param(
        0.0,
        lo=0.0,
        hi=100.0,
        doc="Reverse-KL penalty KL(pi_new || pi_old) on the policy loss (search-track document: "
        "0.01); 0 = plain clipped PPO.",
    )
    value_norm: bool = P.param(True, doc="Running value normalisation (debiased EMA).")
    value_norm_decay: float = P.param(0.99999, lo=0.0, hi=1.0, doc="Value-norm EMA decay.")
    hidden: int = P.param(64, lo=1, hi=4096, doc="MLP width and GRU state size.")
    mlp_layers: int = P.param(2, lo=1, hi=16, doc="MLP blocks before the GRU.")
    activation: str = P.param(
        "relu", choices=("relu", "tanh", "elu", "gelu"), doc="MLP activation."
    )
    recurrent: bool = P.param(True, doc="GRU in actor and critic; False = feed-forward.")
    layer_norm: bool = P.param(
        True, doc="LayerNorms in the trunks (reference); off trains ~3x faster on CPU."
    )
    critic: str = P.param(
        "centralized", choices=("centralized", "local"), doc="centralized = MAPPO, local = IPPO."
    )
    encoder: str = P.param(
        "mlp",
        choices=ENCODERS,
        doc="Trunk encoder of actor and critic: mlp, or cnn = three conv + max-pool + ReLU stages "
        "then mlp_layers Dense blocks of width hidden (grid envs with obs_shape_chw / "
        "state_shape_chw, e.g. search-track-v0), or gcn = mlp_layers message rounds over the "
        "delivered communication graph (graph envs with graph_layout, e.g. urban-v0; the critic "
        "uses it only when critic=local, else an MLP on the global state; minibatches keep whole "
        "swarms).",
    )
    cnn_channels: str = P.param(
        ",".join(str(c) for c in DEFAULT_CNN_CHANNELS),
        doc="encoder=cnn only: output channels of each convolution stage, comma-separated (or a "
        "list).",
    )
    log_std_init: float = P.param(
        LOG_STD_INIT,
        lo=LOG_STD_MIN,
        hi=LOG_STD_MAX,
        doc="Box actions only: initial log-std of the Gaussian policy (-0.5: std 0.61); the "
        "learned log-std is clipped to the same range.",
    )
    shard: bool = P.param(True, doc="Split environments across all local devices.")


def make_config(overrides: Mapping[str, Any] | None = None) -> MAPPOConfig:
    """A validated :class:`MAPPOConfig`; unknown keys and bad values raise naming the field."""
    overrides = dict(overrides or {})
    if isinstance(overrides.get("cnn_channels"), (list, tuple)):
        overrides["cnn_channels"] = ",".join(str(c) for c in overrides["cnn_channels"])
    cfg = P.apply(MAPPOConfig(), overrides, "mappo")
    channels = P.parse_widths(cfg.cnn_channels, "mappo", field="cnn_channels")
    cfg = dataclasses.replace(cfg, cnn_channels=",".join(str(c) for c in channels))
    if cfg.rollout_len % cfg.chunk_len != 0:
        raise ValueError(
            f"mappo: 'rollout_len' = {cfg.rollout_len} must be a multiple of 'chunk_len' = "
            f"{cfg.chunk_len} (chunks never cross the rollout boundary)"
        )
    return cfg
