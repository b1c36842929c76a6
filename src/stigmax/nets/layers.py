"""Layers every network shares: initialisation gains, activations by name, the MLP torso."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import flax.linen as nn
import jax

Array = jax.Array
Initializer = Callable[..., Array]


RELU_GAIN = math.sqrt(2.0)
"""Orthogonal-init gain that keeps activations' scale through a ReLU layer."""
POLICY_GAIN = 0.01
"""Policy-head gain: near-uniform initial policies, so early updates do not collapse exploration."""
VALUE_GAIN = 1.0
"""Value-head gain."""
INVALID_LOGIT = -1e10
"""Logit given to invalid actions. Finite, unlike ``-inf``, so entropies and gradients stay finite."""
_PAD_LOGIT = -2e10
"""Logit of the padding slots of a sub-action with fewer choices than the largest one. Below
:data:`INVALID_LOGIT` so padding stays impossible even if every real choice of a sub-action is masked."""

_ACTIVATIONS: dict[str, tuple[Callable[[Array], Array], float]] = {
    "relu": (nn.relu, RELU_GAIN),
    "tanh": (nn.tanh, 5.0 / 3.0),
    "elu": (nn.elu, 1.0),
    "gelu": (nn.gelu, 1.0),
}


def orthogonal(gain: float = 1.0) -> Initializer:
    """Orthogonal kernel initializer scaled by ``gain``: ``W^T W = gain² I`` when ``in >= out``."""
    return nn.initializers.orthogonal(scale=gain)


def activation_by_name(name: str) -> tuple[Callable[[Array], Array], float]:
    """Returns ``(activation, orthogonal gain)`` for ``name``.

    Raises:
        ValueError: naming the allowed activations when ``name`` is unknown.
    """
    if name not in _ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; allowed: {', '.join(sorted(_ACTIVATIONS))}")
    return _ACTIVATIONS[name]


class MLP(nn.Module):
    """Optional input LayerNorm, then ``Dense → activation → LayerNorm`` blocks.

    The input LayerNorm stands in for observation normalisation (MAPPO's ``feature_norm``); the per-block
    LayerNorm keeps activations on one scale however the observation features are scaled.

    Attributes:
        hidden: width of each block, e.g. ``(64, 64)``.
        activation: one of ``relu``, ``tanh``, ``elu``, ``gelu``; sets the init gain too.
        layer_norm: LayerNorm after each block's activation.
        input_norm: LayerNorm on the raw input.
        kernel_init: ``orthogonal`` (with the activation's gain, the default) or ``uniform``
            (:func:`kernel_initializer`).
    """

    hidden: Sequence[int]
    activation: str = "relu"
    layer_norm: bool = True
    input_norm: bool = True
    kernel_init: str = "orthogonal"

    @nn.compact
    def __call__(self, x: Array) -> Array:
        """``x (..., F) -> (..., hidden[-1])``; any leading axes."""
        act, gain = activation_by_name(self.activation)
        if self.input_norm:
            x = nn.LayerNorm(name="input_norm")(x)
        for i, width in enumerate(self.hidden):
            x = nn.Dense(
                width,
                kernel_init=kernel_initializer(self.kernel_init, gain),
                bias_init=nn.initializers.zeros,
                name=f"dense_{i}",
            )(x)
            x = act(x)
            if self.layer_norm:
                x = nn.LayerNorm(name=f"norm_{i}")(x)
        return x


def kernel_initializer(kind: str, gain: float) -> nn.initializers.Initializer:
    """Kernel initialiser by name: ``orthogonal`` (the stigmax convention, with ``gain``) or
    ``uniform``, ``U(±1/√fan_in)`` (PyTorch's ``nn.Linear`` default, what the common SAC
    implementations train with; ``gain`` is ignored). The orthogonal one costs about a second of
    XLA compile per layer shape on CPU (a QR decomposition each).

    Raises:
        ValueError: naming the allowed kinds.
    """
    if kind == "uniform":
        return nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")
    if kind == "orthogonal":
        return orthogonal(gain)
    raise ValueError(f"unknown kernel_init {kind!r}; allowed: 'uniform', 'orthogonal'")
