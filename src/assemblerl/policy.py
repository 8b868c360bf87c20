"""The AssembleRL policy network: a 3-layer GCN features extractor and 2x256 MLP heads.

Paper, Sect. III-D (eq. 2-4): ``P = MLP(GNN(X, A))`` with

    GNN(X, A) = ReLU(GCo(ReLU(GCo(ReLU(GCo(X, A)), A)), A))

where ``GCo`` is Kipf & Welling's graph convolution, ``Z = GNN(X, A)`` of shape
``(N + 6N, 256)`` is flattened, and ``MLP`` has two hidden layers with ReLU. In
stable-baselines3 terms the GNN is a :class:`BaseFeaturesExtractor`
(:class:`AssemblyGCNExtractor`) and the MLP is the policy's ``net_arch``; PPO's actor and
critic each get their own two hidden layers on top of the shared extractor.
:func:`policy_kwargs` gives the arguments for ``PPO("MultiInputPolicy", env,
policy_kwargs=...)`` and ``sb3_contrib.MaskablePPO`` alike.

Graph convolution: :class:`torch_geometric.nn.DenseGCNConv` with ``add_loop=True``
computes ``D^-1/2 (A + I) D^-1/2 X W + b`` with ``D`` the degree matrix of ``A + I``:
exactly Kipf's renormalised propagation rule for a 0/1 symmetric adjacency without self
loops, which is what the environment provides. (The layer *sets* the diagonal to 1
rather than adding to it, so an adjacency that already had self loops would not count
them twice.) The self loop also means every node, connected or not, keeps its own
feature, and an isolated node's output depends on its own feature only.

The official code (METU-KALFA/AssembleRL, ``assembly_learning/utils/graph.py``) has no
ReLU after its third layer, where the paper's eq. 3 has one; the default follows the
paper, and ``last_relu=False`` (:class:`AssemblyGCNExtractor`, :func:`policy_kwargs`)
gives the official code's network.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import Tensor, nn
from torch_geometric.nn import DenseGCNConv

from assemblerl.errors import AssemblerlError

__all__ = [
    "ADJACENCY",
    "NODE_FEATURES",
    "AssemblyGCNExtractor",
    "ObservationSpaceError",
    "graph_shape",
    "policy_kwargs",
]

NODE_FEATURES = "node_features"
ADJACENCY = "adjacency"
N_GCN_LAYERS = 3  # paper eq. 3


class ObservationSpaceError(AssemblerlError, ValueError):
    """An observation space that the assembly policy cannot read (missing key, bad shape)."""


def _box(space: gym.spaces.Dict, key: str) -> gym.spaces.Box:
    if key not in space.spaces:
        raise ObservationSpaceError(
            f"observation space has no {key!r} entry; keys: {', '.join(space.spaces)}"
        )
    sub = space.spaces[key]
    if not isinstance(sub, gym.spaces.Box) or len(sub.shape) not in (1, 2):
        raise ObservationSpaceError(f"observation {key!r} must be a 1-D or 2-D Box, got {sub}")
    return sub


def graph_shape(observation_space: gym.Space) -> tuple[int, int]:
    """``(n_nodes, node_feature_dim)`` of an assembly observation space.

    Accepts the env's two layouts: ``node_features`` ``(M, F)`` with ``adjacency``
    ``(M, M)``, or both flattened row-major (``(M * F,)`` and ``(M * M,)``, the
    default ``obs_layout="flat"`` that SB3's checker asks for).

    :raises ObservationSpaceError: not a Dict with such ``node_features`` / ``adjacency``.
    """
    if not isinstance(observation_space, gym.spaces.Dict):
        raise ObservationSpaceError(
            f"expected a gymnasium.spaces.Dict observation space, got {observation_space}"
        )
    nodes = _box(observation_space, NODE_FEATURES).shape
    adj_shape = _box(observation_space, ADJACENCY).shape
    if len(adj_shape) == 1:
        n_nodes = math.isqrt(adj_shape[0])
        flat_ok = len(nodes) == 1 and n_nodes * n_nodes == adj_shape[0] and nodes[0] % n_nodes == 0
        if not flat_ok:
            raise ObservationSpaceError(
                f"flat adjacency {adj_shape} and node_features {nodes} do not describe a graph"
            )
        return n_nodes, nodes[0] // n_nodes
    n_nodes, n_features = nodes if len(nodes) == 2 else (-1, -1)
    if adj_shape != (n_nodes, n_nodes):
        raise ObservationSpaceError(
            f"adjacency shape {adj_shape} does not match node_features shape {nodes}"
        )
    return int(n_nodes), int(n_features)


class AssemblyGCNExtractor(BaseFeaturesExtractor):
    """Three Kipf GCN layers (ReLU after each) over the assembly graph, flattened.

    Input: the ``node_features`` ``(B, M, F)`` and ``adjacency`` ``(B, M, M)`` entries
    of the observation (``M = 7N`` nodes); ``action_mask`` and any other entry are
    ignored. Output: ``(B, M * hidden)`` -- node ``j``'s features occupy columns
    ``j * hidden : (j + 1) * hidden``. The whole SB3 batch goes through each layer at
    once (dense batched matmuls, no loop over samples).

    :param observation_space: the environment's Dict observation space.
    :param hidden: width of every GCN layer (256 in the paper).
    :param last_relu: a ReLU after the third layer too (the paper's eq. 3); False: none
        there, as in the official code.
    :raises ObservationSpaceError: see :func:`graph_shape`.
    :raises ValueError: ``hidden < 1``.
    """

    def __init__(
        self, observation_space: gym.spaces.Dict, hidden: int = 256, last_relu: bool = True
    ) -> None:
        if hidden < 1:
            raise ValueError(f"hidden must be >= 1, got {hidden}")
        n_nodes, n_features = graph_shape(observation_space)
        super().__init__(observation_space, features_dim=n_nodes * hidden)
        self.n_nodes = n_nodes
        self.n_features = n_features
        self.hidden = hidden
        self.last_relu = bool(last_relu)
        widths = [n_features] + [hidden] * N_GCN_LAYERS
        self.convs = nn.ModuleList(
            DenseGCNConv(c_in, c_out) for c_in, c_out in itertools.pairwise(widths)
        )

    def node_embeddings(self, x: Tensor, adj: Tensor) -> Tensor:
        """``Z = GNN(X, A)``: ``(B, M, hidden)`` from ``x`` ``(B, M, F)``, ``adj`` ``(B, M, M)``."""
        h = x
        last = len(self.convs) - 1
        for i, conv in enumerate(self.convs):
            h = conv(h, adj, add_loop=True)
            if i < last or self.last_relu:
                h = torch.relu(h)
        return h

    def forward(self, observations: dict[str, Tensor]) -> Tensor:
        x = observations[NODE_FEATURES].float()
        adj = observations[ADJACENCY].float()
        m, f = self.n_nodes, self.n_features
        x = x.reshape(-1, m, f)  # flat or matrix layout, batched or not
        adj = adj.reshape(-1, m, m)
        return self.node_embeddings(x, adj).flatten(start_dim=1)


def policy_kwargs(
    hidden: int = 256, net_arch: Sequence[int] = (256, 256), last_relu: bool = True
) -> dict[str, Any]:
    """``policy_kwargs`` of the paper's network for ``(Maskable)PPO("MultiInputPolicy", ...)``.

    GCN extractor of width ``hidden``, then separate actor and critic MLPs with hidden
    layers ``net_arch`` and ReLU activations (paper eq. 4; SB3's default would be Tanh).
    ``last_relu=False``: no ReLU after the third GCN layer (the official code's network;
    see the module docstring).

    >>> sorted(policy_kwargs())
    ['activation_fn', 'features_extractor_class', 'features_extractor_kwargs', 'net_arch']
    """
    layers = [int(w) for w in net_arch]
    if any(w < 1 for w in layers):
        raise ValueError(f"net_arch widths must be >= 1, got {list(net_arch)}")
    return {
        "features_extractor_class": AssemblyGCNExtractor,
        "features_extractor_kwargs": {"hidden": int(hidden), "last_relu": bool(last_relu)},
        "net_arch": {"pi": list(layers), "vf": list(layers)},
        "activation_fn": nn.ReLU,
    }
