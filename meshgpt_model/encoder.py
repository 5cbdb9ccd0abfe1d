"""MeshGPT's encoder E: GraphSAGE over the face graph of each mesh.

MeshGPT (Siddiqui et al., CVPR 2024), Sec. 3.1: "The network's encoder E employs graph
convolutions on mesh faces, where each face forms a node and neighboring faces are connected by
undirected edges. [...] These features undergo processing through a stack of SAGEConv layers,
extracting a feature vector for each face." Appendix "Per Vertex Residual Vector Quantization"
fixes the output width at 576 (3 corners x 192).

A padded batch becomes one disjoint graph (:func:`batch_face_graph`): the real faces of every mesh
are packed one after another and each mesh's edges are shifted by the number of faces before it,
so no message crosses from one mesh to another and padding never enters the graph.
"""

from __future__ import annotations

import itertools

import torch
from torch import nn
from torch_geometric.nn import SAGEConv


def batch_face_graph(
    face_mask: torch.Tensor, adjacency: torch.Tensor, adjacency_counts: torch.Tensor
) -> torch.Tensor:
    """Edges of the disjoint union of a padded batch's face graphs, over packed face indices.

    Faces are packed in row-major order of ``face_mask`` (mesh 0's faces, then mesh 1's, ...),
    which is the order of ``tensor[face_mask]``. Each unordered pair becomes two directed edges,
    since SAGEConv aggregates over incoming edges and the face graph is undirected.

    Args:
        face_mask: ``(B, F)`` bool, True on real faces; real faces come first in each row, as
            :func:`meshgpt_model.data.collate_meshes` pads them.
        adjacency: ``(B, E, 2)`` int64 face index pairs per mesh, ``-1`` past each mesh's count.
        adjacency_counts: ``(B,)`` int64 valid pairs per mesh.

    Returns:
        edge_index: ``(2, 2 * sum(adjacency_counts))`` int64, PyG's (source, target) layout.
    """
    face_counts = face_mask.sum(1)  # (B,)
    offsets = torch.cumsum(face_counts, 0) - face_counts  # (B,) packed index of each mesh's face 0
    slot = torch.arange(adjacency.shape[1], device=adjacency.device)  # (E,)
    valid = slot[None, :] < adjacency_counts[:, None]  # (B, E)
    pairs = (adjacency + offsets[:, None, None])[valid]  # (E_total, 2)
    return torch.cat([pairs.T, pairs.T.flip(0)], dim=1)  # (2, 2 E_total)


class FaceGraphEncoder(nn.Module):
    """A stack of SAGEConv layers (Hamilton et al., NeurIPS 2017) over the face graph.

    Every layer but the last is ``SAGEConv -> BatchNorm -> ReLU``; the last is a plain SAGEConv so
    that the features that get quantized are not clipped at zero (the official release does the
    same). SAGEConv with mean aggregation computes
    ``x_i' = W_1 x_i + W_2 mean_{j in N(i)} x_j``: a face with no neighbours keeps its own term.

    Args:
        in_dim: width of the input face features (196 with the paper's encoding).
        widths: output width of each layer; the last is the face feature width (576 in the
            paper: 3 corners x 192).

    Shapes:
        x: ``(N, in_dim)`` packed real faces of the whole batch; edge_index: ``(2, E)``
        -> ``(N, widths[-1])``.
    """

    def __init__(self, in_dim: int, widths: tuple[int, ...]):
        super().__init__()
        dims = (in_dim, *widths)
        self.convs = nn.ModuleList(SAGEConv(a, b, aggr="mean") for a, b in itertools.pairwise(dims))
        # Nodes are only real faces, so a plain BatchNorm1d over (N, C) never sees padding.
        self.norms = nn.ModuleList(nn.BatchNorm1d(w) for w in widths[:-1])
        self.out_dim = widths[-1]

    def forward(self, x: torch.Tensor, edge_index: torch.Tensor) -> torch.Tensor:
        for conv, norm in zip(self.convs[:-1], self.norms):
            x = torch.relu(norm(conv(x, edge_index)))  # (N, w)
        return self.convs[-1](x, edge_index)  # (N, out_dim)
