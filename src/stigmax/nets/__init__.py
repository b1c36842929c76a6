"""Neural-network building blocks shared by every trainer (flax.linen)."""

from stigmax.nets.core import (
    INVALID_LOGIT,
    MLP,
    POLICY_GAIN,
    RELU_GAIN,
    VALUE_GAIN,
    CategoricalHead,
    FeedForwardActor,
    FeedForwardCritic,
    MultiCategorical,
    RecurrentActor,
    RecurrentCritic,
    ResetGRU,
    ValueHead,
    activation_by_name,
    orthogonal,
)

__all__ = [
    "INVALID_LOGIT",
    "MLP",
    "POLICY_GAIN",
    "RELU_GAIN",
    "VALUE_GAIN",
    "CategoricalHead",
    "FeedForwardActor",
    "FeedForwardCritic",
    "MultiCategorical",
    "RecurrentActor",
    "RecurrentCritic",
    "ResetGRU",
    "ValueHead",
    "activation_by_name",
    "orthogonal",
]
