"""Training algorithms: ``ppo_core`` holds the pieces every PPO-family trainer shares, ``mappo`` the
recurrent MAPPO/IPPO trainer, ``curriculum`` its stages and phases, ``sac`` multi-agent Soft
Actor-Critic for continuous actions, ``ddpg`` multi-agent DDPG, ``offpolicy`` what those two share.

The SAC and DDPG names are imported on first use (``from stigmax.algos import SAC``), so importing
``ppo_core`` through this package does not pull in the networks and the trainers."""

from typing import Any

from stigmax.algos.ppo_core import (
    LossInfo,
    RunningMoments,
    ValueNormalizer,
    chunk_sequences,
    chunk_start_carries,
    gae,
    huber,
    make_optimizer,
    masked_mean,
    next_values_from,
    normalize_advantages,
    ppo_losses,
    unchunk_sequences,
)

_SAC_NAMES = (
    "SAC",
    "ReplayBuffer",
    "SACConfig",
    "SquashedGaussianActor",
    "TanhNormal",
    "TwinQ",
    "polyak",
    "sac_policy",
)
_DDPG_NAMES = ("DDPG", "DDPGConfig", "DeterministicActor", "ddpg_policy")

__all__ = [
    "DDPG",
    "SAC",
    "DDPGConfig",
    "DeterministicActor",
    "LossInfo",
    "ReplayBuffer",
    "RunningMoments",
    "SACConfig",
    "SquashedGaussianActor",
    "TanhNormal",
    "TwinQ",
    "ValueNormalizer",
    "chunk_sequences",
    "chunk_start_carries",
    "ddpg_policy",
    "gae",
    "huber",
    "make_optimizer",
    "masked_mean",
    "next_values_from",
    "normalize_advantages",
    "polyak",
    "ppo_losses",
    "sac_policy",
    "unchunk_sequences",
]


def __getattr__(name: str) -> Any:
    """The SAC and DDPG names, from :mod:`stigmax.algos.sac` and :mod:`stigmax.algos.ddpg`, on first
    use."""
    if name in _SAC_NAMES:
        from stigmax.algos import sac

        return getattr(sac, name)
    if name in _DDPG_NAMES:
        from stigmax.algos import ddpg

        return getattr(ddpg, name)
    raise AttributeError(f"module 'stigmax.algos' has no attribute {name!r}")
