"""The graph torso (``encoder='gcn'``): message rounds over each step's delivered communication links,
read from the env's ``graph_layout`` rows, so each agent's embedding uses only what reached it."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from stigmax.nets.conv import (
    _three_sizes,
)
from stigmax.nets.layers import (
    activation_by_name,
    kernel_initializer,
)

Array = jax.Array
Initializer = Callable[..., Array]


def _check_graph_layout(graph_layout: Sequence[int], owner: str) -> tuple[int, int, int]:
    """``graph_layout`` as a validated ``(local_dim, msg_dim, num_agents)`` tuple of positive ints.

    Raises:
        ValueError: naming ``owner`` and ``graph_layout`` when it is not three positive sizes.
    """
    return _three_sizes(  # type: ignore[return-value]
        graph_layout,
        owner,
        "graph_layout",
        "(local_dim, msg_dim, num_agents)",
        "(the env's graph_layout), as encoder 'gcn' needs",
    )


class GraphEncoder(nn.Module):
    """Message-passing rounds over the step's delivered communication graph: a decentralized embedding.

    Input contract (the env's ``graph_layout = (local_dim, msg_dim, N)``): each agent's flat row is
    ``[local (local_dim) | msg (msg_dim) | received (N) | link_quality (N) | proximity (N)]``, where in
    agent ``i``'s row ``received[j]`` is 1 iff ``i`` received ``j``'s message this step (0 on the
    diagonal and for dead agents), ``link_quality[j]`` and ``proximity[j]`` are edge features in
    [0, 1] (meaningful only where received), and the ``msg`` block of row ``j`` is what ``j`` broadcast
    (what its receivers got; the env has already applied the latency). The rows of one swarm are
    contiguous and in agent order, so an input ``(..., B, F)`` with ``B = G·N`` holds ``G`` swarms.

    The computation, per swarm (``r`` = received, ``e_ij = [quality_ij, proximity_ij]``)::

        h_i = Dense(local_i)                  # the agent's own state
        m_j = Dense(msg_j)                    # round 1: the content j's receivers actually got
        for l in 1..layers:
            gate_ij = sigmoid(w_l · e_ij + b_l)  # one scalar per link: how much it carries
            agg_i   = Σ_j r_ij · gate_ij · W_l m_j / max(1, Σ_j r_ij)
            h_i     = act(U_l h_i + agg_i)    (+ LayerNorm when layer_norm)
            m_j     = h_j                     # next round: the neighbours' current embeddings

    Why this shape: agent ``i``'s output depends only on its own row and on what reached it over
    delivered links, from agents at most ``layers`` delivered hops away. Nothing is read from a
    neighbour's row that was not delivered to ``i`` (a non-received ``j`` has ``r_ij = 0``, so its
    message, its local state and the features of that edge have no effect). The embedding can thus
    be computed on board at execution, one message exchange per layer: the policy stays decentralized
    although it is trained on the whole swarm's batch. The mean over received messages (not the sum)
    keeps the scale independent of the number of neighbours, and an agent that received nothing still
    acts on its own state.

    What the rounds mean: each layer is one message round over *this step's* delivered links. The
    first round's content is the delivered ``msg`` block, to which the env has applied the link
    latency. Later rounds send the neighbours' embeddings again over the *same* link realization,
    without further latency or losses: a stated simplification (on hardware those rounds would run
    within the step, over links that may drop independently).

    Attributes:
        graph_layout: ``(local_dim, msg_dim, num_agents)``, the env's ``graph_layout``. The swarm
            size of an input is read from its width, so the encoder runs on any ``num_agents``.
        hidden: width of the embeddings and messages (the output width).
        layers: number of message rounds (``>= 1``).
        activation: activation name after each round; sets the orthogonal init gain.
        layer_norm: LayerNorm after each round's activation. The raw blocks are embedded without an
            input LayerNorm (a block of one or two features would be normalized to a constant).
        kernel_init: ``orthogonal`` or ``uniform`` (:func:`kernel_initializer`).
    """

    graph_layout: Sequence[int]
    hidden: int = 64
    layers: int = 3
    activation: str = "relu"
    layer_norm: bool = True
    kernel_init: str = "orthogonal"

    @nn.compact
    def __call__(self, x: Array) -> Array:
        """``x (..., B, F) -> (..., B, hidden)``, ``B`` a multiple of ``N``; any leading axes.

        Raises:
            ValueError: if ``graph_layout`` is not three positive sizes, ``layers < 1``, the feature
                width is not ``local_dim + msg_dim + 3 N``, or ``B`` is not a multiple of ``N``.
        """
        local_dim, msg_dim, _ = _check_graph_layout(self.graph_layout, "GraphEncoder")
        if int(self.layers) < 1:
            raise ValueError(f"GraphEncoder: 'layers' = {self.layers} must be >= 1")
        # The swarm size is read from the width, not fixed by the layout: the weights act per agent
        # and per link, so a policy trained on 20 robots runs unchanged on 50 or 100.
        extra = x.shape[-1] - local_dim - msg_dim if x.ndim else -1
        n = extra // 3
        width = local_dim + msg_dim + 3 * n
        if x.ndim < 2 or extra < 3 or extra % 3:
            raise ValueError(
                f"GraphEncoder: input of shape {x.shape} has {x.shape[-1] if x.ndim else 0} "
                f"features but graph_layout (local_dim={local_dim}, msg_dim={msg_dim}) needs "
                f"(..., B, local_dim + msg_dim + 3 * num_agents) with num_agents >= 1"
            )
        rows = x.shape[-2]
        if rows % n != 0:
            raise ValueError(
                f"GraphEncoder: {rows} rows (axis -2) are not a multiple of num_agents = {n}; "
                f"the rows must be whole swarms of {n} agents, contiguous and in agent order"
            )
        act, gain = activation_by_name(self.activation)

        def dense(features: int, name: str, g: float = gain) -> nn.Dense:
            return nn.Dense(
                features,
                kernel_init=kernel_initializer(self.kernel_init, g),
                bias_init=nn.initializers.zeros,
                name=name,
            )

        lead = x.shape[:-2]
        x = x.reshape((*lead, rows // n, n, width))  # (..., G, N, F)
        o = local_dim + msg_dim
        local, msg = x[..., :local_dim], x[..., local_dim:o]
        received = x[..., o : o + n]  # (..., G, N_i, N_j)
        edges = jnp.stack([x[..., o + n : o + 2 * n], x[..., o + 2 * n : o + 3 * n]], axis=-1)
        # Row-normalised adjacency: the mean over the messages i received (0 when it received none).
        weights = received / jnp.maximum(1.0, jnp.sum(received, axis=-1, keepdims=True))

        h = dense(self.hidden, "embed_local")(local)  # (..., G, N, H)
        m = dense(self.hidden, "embed_msg")(msg)  # (..., G, N, H): what j's receivers got
        for layer in range(int(self.layers)):
            # One gate per link (not per feature): an (N, N, H) gate tensor made the encoder's
            # gradient 20x slower on CPU for no gain we could measure on urban-v0.
            gate = nn.sigmoid(dense(1, f"gate_{layer}", 1.0)(edges))[..., 0]  # (..., G, Ni, Nj)
            sent = dense(self.hidden, f"message_{layer}")(m)  # (..., G, Nj, H)
            agg = jnp.einsum("...ij,...jh->...ih", weights * gate, sent)
            h = act(dense(self.hidden, f"update_{layer}")(h) + agg)
            if self.layer_norm:
                h = nn.LayerNorm(name=f"norm_{layer}")(h)
            m = h  # the next round resends the current embeddings over the same delivered links
        return h.reshape((*lead, rows, self.hidden))
