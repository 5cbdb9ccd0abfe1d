"""Our tokenized datasets as meshgpt-pytorch's inputs (lucidrains/meshgpt-pytorch, ``pip install
meshgpt-pytorch``), so the same shards train either implementation.

meshgpt-pytorch's ``MeshAutoencoder`` and ``MeshTransformer`` take ``vertices (B, V, 3)`` float
in ``coor_continuous_range`` (default ``(-1, 1)``), ``faces (B, F, 3)`` long padded with -1, and
optionally ``face_edges (B, E, 2)`` long, the pairs of faces that share an edge (padded with -1;
it derives them itself when not given). It discretizes each coordinate into
``num_discrete_coors`` bins as ``round((x - lo) / (hi - lo) * n - 0.5)``, so the bin centres

    x = lo + (q + 0.5) / n * (hi - lo)

come back as exactly our bins ``q`` when ``num_discrete_coors`` is the dataset's ``levels`` (32
for the micro benchmark, 128 for the paper). Faces keep our order (z-y-x vertex order, faces
sorted as the paper does) and winding; ``face_edges`` come from our stored adjacency (faces
sharing an edge) written as meshgpt-pytorch's ``derive_face_edges_from_faces`` writes its
default graph: every ordered pair ``(i, j)`` of faces that share an edge, and ``(i, i)``, in
row-major order.

    from meshgpt_model.train.peer import PeerDataset, peer_collate
    data = PeerDataset("data/quickstart/tokenized", split="train")
    batch = peer_collate([data[0], data[1]])
    autoencoder = meshgpt_pytorch.MeshAutoencoder(num_discrete_coors=data.levels)
    loss = autoencoder(**batch)

This module needs torch and numpy only; it never imports meshgpt-pytorch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from meshgpt_data.formats.tokenized import TokenizedDataset, TokenizedMesh

#: meshgpt-pytorch's defaults: its coordinate range and its padding value.
CONTINUOUS_RANGE = (-1.0, 1.0)
PAD_ID = -1


def peer_vertices(vertices: np.ndarray, levels: int, continuous_range: tuple[float, float] = CONTINUOUS_RANGE) -> np.ndarray:
    """Our integer bins ``(V, 3)`` -> float32 positions that meshgpt-pytorch discretizes back to
    the same bins with ``num_discrete_coors=levels`` (the bin centres in ``continuous_range``)."""
    lo, hi = continuous_range
    q = np.asarray(vertices, dtype=np.float64)
    if len(q) and (q.min() < 0 or q.max() >= levels):
        raise ValueError(f"vertex bins must lie in 0..{levels - 1}")
    return (lo + (q + 0.5) / levels * (hi - lo)).astype(np.float32)


def peer_bins(vertices: np.ndarray, levels: int, continuous_range: tuple[float, float] = CONTINUOUS_RANGE) -> np.ndarray:
    """meshgpt-pytorch's discretization of float positions ``(V, 3)`` (its ``discretize``,
    written from its definition): the inverse of :func:`peer_vertices`."""
    lo, hi = continuous_range
    t = (np.asarray(vertices, dtype=np.float64) - lo) / (hi - lo) * levels - 0.5
    return np.clip(np.round(t), 0, levels - 1).astype(np.int64)


def peer_face_edges(adjacency: np.ndarray, faces: int) -> np.ndarray:
    """``(E, 2)`` pairs ``i < j`` of faces sharing an edge -> meshgpt-pytorch's face edges:
    both directions and every face with itself, sorted row-major, ``(2E + F, 2)`` int64."""
    a = np.asarray(adjacency, dtype=np.int64).reshape(-1, 2)
    if len(a) and (a.min() < 0 or a.max() >= faces):
        raise ValueError(f"adjacency names faces outside 0..{faces - 1}")
    self_pairs = np.repeat(np.arange(faces, dtype=np.int64)[:, None], 2, axis=1)
    pairs = np.concatenate([a, a[:, ::-1], self_pairs])
    return np.unique(pairs, axis=0)  # sorted by i, then j


def peer_item(mesh: TokenizedMesh, levels: int, continuous_range: tuple[float, float] = CONTINUOUS_RANGE) -> dict:
    """One tokenized mesh as meshgpt-pytorch's dataset item: ``{"vertices": (V, 3) float32,
    "faces": (F, 3) long, "face_edges": (E, 2) long}`` tensors."""
    return {
        "vertices": torch.from_numpy(peer_vertices(mesh.vertices, levels, continuous_range)),
        "faces": torch.from_numpy(np.asarray(mesh.faces, dtype=np.int64)),
        "face_edges": torch.from_numpy(peer_face_edges(mesh.adjacency, len(mesh.faces))),
    }


class PeerDataset(torch.utils.data.Dataset):
    """A tokenized dataset (a split, categories, as :class:`TokenizedDataset` selects them) as
    meshgpt-pytorch items (:func:`peer_item`); ``ids[i]`` is item ``i``'s model id."""

    def __init__(self, path: str | Path, split: str | None = "train", category=None,
                 continuous_range: tuple[float, float] = CONTINUOUS_RANGE):
        self.dataset = TokenizedDataset(path, split=split, category=category)
        self.levels = self.dataset.levels
        self.continuous_range = continuous_range

    def __len__(self) -> int:
        return len(self.dataset)

    @property
    def ids(self) -> list[str]:
        return [m.id for m in self.dataset]

    def __getitem__(self, i: int) -> dict:
        return peer_item(self.dataset[i], self.levels, self.continuous_range)


def peer_collate(items: list[dict], pad_id: int = PAD_ID) -> dict:
    """Pad a list of :func:`peer_item` dicts into a batch, every tensor padded with ``pad_id``
    as meshgpt-pytorch's own ``custom_collate`` does: ``vertices (B, V, 3)``, ``faces (B, F, 3)``,
    ``face_edges (B, E, 2)``."""
    if not items:
        raise ValueError("no items to collate")
    out = {}
    for key in items[0]:
        rows = [item[key] for item in items]
        out[key] = torch.nn.utils.rnn.pad_sequence(rows, batch_first=True, padding_value=pad_id)
    return out
