"""Training algorithms: ``ppo_core`` holds the pieces every PPO-family trainer shares, ``mappo`` the
recurrent MAPPO/IPPO trainer, ``curriculum`` its stages and phases."""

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

__all__ = [
    "LossInfo",
    "RunningMoments",
    "ValueNormalizer",
    "chunk_sequences",
    "chunk_start_carries",
    "gae",
    "huber",
    "make_optimizer",
    "masked_mean",
    "next_values_from",
    "normalize_advantages",
    "ppo_losses",
    "unchunk_sequences",
]
