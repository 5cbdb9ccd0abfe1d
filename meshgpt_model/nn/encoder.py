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
import warnings

import torch
import torch.nn.functional as F
from torch import nn
from torch_geometric.nn import SAGEConv

#: Face graphs the encoder can run on: faces sharing an edge (the paper's "neighboring faces", the
#: dataset's stored adjacency) or faces sharing a vertex (the authors' code).
FACE_GRAPHS = ("edge", "vertex")


def batch_face_graph(
    face_mask: torch.Tensor, adjacency: torch.Tensor, adjacency_counts: torch.Tensor
) -> torch.Tensor:
    """Edges of the disjoint union of a padded batch's face graphs, over packed face indices.

    Faces are packed in row-major order of ``face_mask`` (mesh 0's faces, then mesh 1's, ...),
    which is the order of ``tensor[face_mask]``. Each unordered pair becomes two directed edges,
    since SAGEConv aggregates over incoming edges and the face graph is undirected.

    Args:
        face_mask: ``(B, F)`` bool, True on real faces; real faces come first in each row, as
            :func:`meshgpt_model.train.data.collate_meshes` pads them.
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


def vertex_face_pairs(faces: torch.Tensor) -> torch.Tensor:
    """Unordered pairs of faces that share at least one vertex (trimesh's ``face_neighborhood``).

    Corners are sorted by vertex and every two corners of the same vertex make a pair, so the cost
    is the sum of squared vertex valences, never faces x faces; faces sharing an edge meet at two
    vertices and are kept once.

    Shapes: faces ``(N, 3)`` int64 vertex ids -> ``(E, 2)`` int64 face index pairs, ``a < b``,
    sorted.
    """
    n = faces.shape[0]
    device = faces.device
    vertex = faces.reshape(-1)  # (3N,)
    face = torch.arange(n, device=device).repeat_interleave(3)  # (3N,)
    vertex, order = torch.sort(vertex, stable=True)
    face = face[order]
    _, group_sizes = torch.unique_consecutive(vertex, return_counts=True)  # (G,)
    group_end = torch.cumsum(group_sizes, 0).repeat_interleave(group_sizes)  # (3N,) one past each group
    later = group_end - torch.arange(3 * n, device=device) - 1  # (3N,) corners after this one in its group
    first = torch.arange(3 * n, device=device).repeat_interleave(later)  # (P,)
    starts = torch.cumsum(later, 0) - later  # (3N,)
    second = first + 1 + torch.arange(len(first), device=device) - starts.repeat_interleave(later)  # (P,)
    a, b = face[first], face[second]
    pairs = torch.stack([torch.minimum(a, b), torch.maximum(a, b)], 1)  # (P, 2)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]  # a face with a repeated vertex meets itself
    key = torch.unique(pairs[:, 0] * n + pairs[:, 1])  # sorted, deduplicated
    return torch.stack([key // max(n, 1), key % max(n, 1)], 1)


def batch_vertex_face_graph(face_mask: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Like :func:`batch_face_graph`, with faces connected when they share a vertex.

    Args:
        face_mask: ``(B, F)`` bool, True on real faces (first in each row).
        faces: ``(B, F, 3)`` int64 vertex indices per mesh, ``-1`` on padded faces.

    Returns:
        edge_index: ``(2, 2 E)`` int64 over packed face indices, both directions.
    """
    b, f = face_mask.shape
    n_vertices = int(faces.max()) + 1 if faces.numel() else 1
    row = torch.arange(b, device=faces.device)[:, None, None]
    packed = (row * n_vertices + faces)[face_mask]  # (N, 3) vertex ids unique across the batch
    pairs = vertex_face_pairs(packed)  # (E, 2), packed face indices (no pair crosses meshes)
    return torch.cat([pairs.T, pairs.T.flip(0)], dim=1)


class BatchNorm1dAnySize(nn.BatchNorm1d):
    """BatchNorm1d that also takes a training batch of one row: batch statistics of one value
    are undefined (torch raises "Expected more than 1 value per channel"), so such a batch is
    normalised with the running statistics, which it leaves unchanged, and a warning says so.

    Runs in fp32 under bf16 autocast (:func:`fp32_batch_norm`) and returns fp32.

    Shapes: ``(N, C)`` -> ``(N, C)``.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return fp32_batch_norm(self, x)


def fp32_batch_norm(norm: nn.BatchNorm1d, x: torch.Tensor) -> torch.Tensor:
    """``norm`` over ``(N, C)`` rows in float32, whatever the autocast: batch statistics summed
    in bf16 (8-bit mantissa) over thousands of faces lose the variance, and the running
    averages that eval mode uses would drift; the mean and variance are cheap, so they stay fp32
    (under bf16 autocast the next layer casts the fp32 result back to bf16)."""
    with torch.autocast(x.device.type, enabled=False):
        x = x.float()
        if norm.training and x.shape[0] == 1:
            return one_row_batch_norm(norm, x)
        return nn.BatchNorm1d.forward(norm, x)


def one_row_batch_norm(norm: nn.BatchNorm1d, x: torch.Tensor) -> torch.Tensor:
    """``norm`` applied to a one-row ``(1, C)`` training batch with its running statistics."""
    warnings.warn(
        "a training micro-batch holds a single face: batch norm uses its running statistics for it",
        stacklevel=3,
    )
    return F.batch_norm(x, norm.running_mean, norm.running_var, norm.weight, norm.bias, False, 0.0, norm.eps)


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
        self.norms = nn.ModuleList(BatchNorm1dAnySize(w) for w in widths[:-1])
        self.out_dim = widths[-1]

    def forward(self, x: torch.Tensor, edge_index: torch.Tensor) -> torch.Tensor:
        for conv, norm in zip(self.convs[:-1], self.norms):
            x = torch.relu(norm(conv(x, edge_index)))  # (N, w)
        return self.convs[-1](x, edge_index)  # (N, out_dim)
