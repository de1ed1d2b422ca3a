"""The R-GCN graph encoder with fixed, seeded weights, and graph batching.

Layer l (the HyperDCM paper's scene-graph encoder, Schlichtkrull et al.'s R-GCN):
    h_i' = sigma( sum_r sum_{j in N_r(i)} W_r h_j / |N_r(i)| + W_0 h_i + b )
with torch-geometric's ``RGCNConv(aggr="mean", root_weight=True)``: the
normaliser c_{i,r} = |N_r(i)| is the in-degree of i under relation r alone.
(With the optional pyg_lib segment-matmul kernel RGCNConv would divide by the
total in-degree instead; :func:`disable_segment_matmul` turns that path off,
and the tests check the per-relation mean against a hand computation.)
sigma (ReLU by default) follows every layer but the last; the graph
embedding z is the mean of the last layer's node states (global mean pool).

Messages flow along edges subject -> object. With ``add_inverse`` every edge
also gets a reversed copy of type r + R, so subjects hear their objects too.

Weights are drawn once from a local ``torch.Generator`` seeded by config
(Glorot-uniform for every matrix, zeros for biases), by parameter name in
sorted order, so they do not depend on the global RNG or on torch-geometric's
own initialiser.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn


def disable_segment_matmul() -> None:
    import torch_geometric.backend

    torch_geometric.backend.use_segment_matmul = False


ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "leaky_relu": nn.LeakyReLU}


class RGCNEncoder(nn.Module):
    def __init__(
        self,
        in_dim: int,
        num_relations: int,
        hidden_dim: int = 128,
        out_dim: int = 128,
        num_layers: int = 2,
        num_bases: int | None = None,
        activation: str = "relu",
    ) -> None:
        from torch_geometric.nn import RGCNConv

        super().__init__()
        disable_segment_matmul()
        dims = [in_dim] + [hidden_dim] * (num_layers - 1) + [out_dim]
        self.convs = nn.ModuleList(
            RGCNConv(a, b, num_relations, num_bases=num_bases, aggr="mean", root_weight=True, bias=True)
            for a, b in zip(dims[:-1], dims[1:])
        )
        self.act = ACTIVATIONS[activation]()
        self.num_relations = num_relations

    def node_states(self, x: Tensor, edge_index: Tensor, edge_type: Tensor) -> Tensor:
        h = x
        for k, conv in enumerate(self.convs):
            h = conv(h, edge_index, edge_type)
            if k < len(self.convs) - 1:
                h = self.act(h)
        return h

    def forward(self, x: Tensor, edge_index: Tensor, edge_type: Tensor, batch: Tensor, num_graphs: int) -> Tensor:
        from torch_geometric.nn import global_mean_pool

        return global_mean_pool(self.node_states(x, edge_index, edge_type), batch, size=num_graphs)


def seeded_init_(model: nn.Module, seed: int) -> nn.Module:
    """Overwrite every parameter from a generator seeded with ``seed``; returns ``model``."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in sorted(model.named_parameters(), key=lambda kv: kv[0]):
            if p.dim() < 2:
                p.zero_()
            else:
                fan_in, fan_out = p.shape[-2], p.shape[-1]
                bound = math.sqrt(6.0 / (fan_in + fan_out))
                p.uniform_(-bound, bound, generator=g)
    return model


@dataclass
class GraphBatch:
    """Many small graphs as one disjoint union, as ``Batch.from_data_list`` builds it."""

    x: Tensor  # (N, F) node features
    edge_index: Tensor  # (2, E) int64, row 0 source, row 1 target, offset per graph
    edge_type: Tensor  # (E,) int64
    batch: Tensor  # (N,) graph index of each node
    num_graphs: int


def collate(
    features: Sequence[np.ndarray],
    edges: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    num_base_relations: int,
    add_inverse: bool,
) -> GraphBatch:
    """Disjoint union of graphs; graph k has node features ``features[k]`` (n_k, F) and
    edges (src, dst, type). Inverse edges (dst -> src, type + R) are appended per graph."""
    sizes = np.array([len(f) for f in features], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]) if len(sizes) else np.zeros(0, np.int64)
    srcs, dsts, typs = [], [], []
    for off, (s, d, t) in zip(offsets, edges):
        s = np.asarray(s, dtype=np.int64) + off
        d = np.asarray(d, dtype=np.int64) + off
        t = np.asarray(t, dtype=np.int64)
        if add_inverse:
            s, d, t = np.concatenate([s, d]), np.concatenate([d, s]), np.concatenate([t, t + num_base_relations])
        srcs.append(s)
        dsts.append(d)
        typs.append(t)
    cat = (lambda parts: np.concatenate(parts) if parts else np.zeros(0, np.int64))
    x = torch.from_numpy(np.concatenate(features).astype(np.float32, copy=False)) if len(features) else torch.zeros(0, 0)
    return GraphBatch(
        x=x,
        edge_index=torch.from_numpy(np.stack([cat(srcs), cat(dsts)])),
        edge_type=torch.from_numpy(cat(typs)),
        batch=torch.from_numpy(np.repeat(np.arange(len(sizes), dtype=np.int64), sizes)),
        num_graphs=len(sizes),
    )
