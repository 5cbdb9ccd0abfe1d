"""torch Dataset over a tokenized dataset, with the paper's online augmentation, and a collate
function that pads faces and adjacency.

Kept in the model package so that ``meshgpt_data`` imports without torch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from meshgpt_data.formats.tokenized import TokenizedDataset
from meshgpt_data.mesh.augment import augmented_tokens

PAD = -1


def mesh_item(vertices: np.ndarray, faces: np.ndarray, adjacency: np.ndarray, index: int = 0) -> dict:
    """One dataset item from token arrays: ``vertices (V, 3)``, ``faces (F, 3)``,
    ``adjacency (E, 2)`` as int64 tensors, plus ``index``; what :func:`collate_meshes` takes."""
    return {
        "vertices": torch.from_numpy(np.asarray(vertices).astype(np.int64)),
        "faces": torch.from_numpy(np.asarray(faces).astype(np.int64)),
        "adjacency": torch.from_numpy(np.asarray(adjacency).astype(np.int64)),
        "index": index,
    }


class MeshTokenDataset(Dataset):
    """One item per model (its selected variant), or per stored mesh with ``variant="all"``.

    With ``augment=True`` each access picks one of the model's stored variants at random
    (decimation augmentation below delta), scales, renormalises and shifts its float vertices
    and re-discretizes them with the canonical ``quantize_mesh``; otherwise the stored tokens are
    returned as they are. Randomness comes from ``seed``, the item index and an epoch counter
    (:meth:`set_epoch`), so runs are reproducible whatever the worker count.

    ``augment_draws=K > 0`` cycles K augmentations per model instead of a fresh one each epoch:
    epoch ``e`` gives draw ``e % K`` (the same augmentation as epoch ``e - K``), built once per
    process and kept (as int16, about 15 bytes per face), and items carry ``"draw"``, so a
    consumer can key its own results by ``(index, draw)`` (the GPT caches its frozen encoder's
    codes that way). For small datasets trained for many epochs; 0 (the default) draws anew.

    Items: ``{"vertices": (V, 3) int64, "faces": (F, 3) int64, "adjacency": (E, 2) int64,
    "index": int}``, plus ``"draw": int`` with ``augment_draws``.
    """

    def __init__(
        self,
        path: str | Path | TokenizedDataset,
        split=None,
        category=None,
        variant: str = "selected",
        augment: bool = False,
        seed: int = 0,
        augment_draws: int = 0,
    ):
        if augment_draws < 0:
            raise ValueError(f"augment_draws must be >= 0, not {augment_draws}")
        base = path if isinstance(path, TokenizedDataset) else TokenizedDataset(path)
        self.data = base.filter(split=split, category=category, variant=variant)
        self.augment = augment
        self.seed = seed
        self.epoch = 0
        self.augment_draws = augment_draws
        self._draws: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def epoch_order(self, seed: int, epoch: int) -> np.ndarray:
        """A random order of the items for ``(seed, epoch)`` that visits a few shards at a time,
        so the reader's bounded shard cache reads each shard once per epoch (a uniform
        permutation would re-read a shard on most items once the data outgrows the cache)."""
        return self.data.block_order(seed=(seed, epoch))

    def __len__(self) -> int:
        return len(self.data)

    def loader(self, batch_size: int, shuffle: bool = True, num_workers: int = 0, seed: int = 0, **kwargs) -> DataLoader:
        """A DataLoader of padded batches (:func:`collate_meshes`); ``shuffle`` takes the order
        from :class:`BlockShuffleSampler` (call ``loader.sampler.set_epoch(e)`` each epoch),
        otherwise the stored order. ``kwargs`` go to ``DataLoader``."""
        sampler = BlockShuffleSampler(self, seed) if shuffle else None
        return DataLoader(self, batch_size=batch_size, sampler=sampler, num_workers=num_workers,
                          collate_fn=collate_meshes, **kwargs)

    def __getitem__(self, i: int) -> dict:
        if self.augment_draws:
            draw = self.epoch % self.augment_draws if self.augment else 0
            if (i, draw) not in self._draws:
                self._draws[(i, draw)] = tuple(a.astype(np.int16) for a in self._tokens(i, draw))
            item = mesh_item(*self._draws[(i, draw)], i)
            item["draw"] = draw
            return item
        return mesh_item(*self._tokens(i, self.epoch), i)

    def _tokens(self, i: int, epoch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Item ``i``'s vertices, faces and adjacency for ``epoch``'s augmentation."""
        if not self.augment:
            mesh = self.data[i]
            return mesh.vertices, mesh.faces, mesh.adjacency
        rng = np.random.default_rng((self.seed, epoch, i))
        start, stop = self.data.model_mesh_range(i)
        mesh = self.data.mesh(int(rng.integers(start, stop)))
        return augmented_tokens(mesh.float_vertices, mesh.float_faces, rng, self.data.levels, self.data.drop_faces)


class BlockShuffleSampler(Sampler[int]):
    """A shuffled order of a :class:`MeshTokenDataset` that the reader's shard cache can serve:
    shards in a random order, a few at a time (as many as half the cache holds), the items of
    those shards in a random order (:meth:`TokenizedDataset.block_order`). Seeded by ``(seed,
    epoch)``; :meth:`set_epoch` moves to the next epoch's order. The order is made in the main
    process, so it is the same for every ``num_workers``. A plain ``RandomSampler`` reads a shard
    for most items once the data outgrows the cache (docs/benchmarks.md)."""

    def __init__(self, dataset: "MeshTokenDataset", seed: int = 0):
        self.dataset = dataset
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.dataset)

    def __iter__(self):
        return iter(self.dataset.epoch_order(self.seed, self.epoch).tolist())


def batch_item(batch: dict, b: int) -> dict:
    """Mesh ``b`` of a :func:`collate_meshes` batch as an item again (its padding cut off), so
    that ``collate_meshes([batch_item(batch, b)])`` is that mesh as a batch of one."""
    cut = {"vertices": "vertex_counts", "faces": "face_counts", "adjacency": "adjacency_counts"}
    item = {key: batch[key][b, : int(batch[count][b])] for key, count in cut.items()}
    item["index"] = int(batch["index"][b])
    return item


def packed_batch(vertices: torch.Tensor, faces: torch.Tensor, face_mask: torch.Tensor, adjacency: torch.Tensor,
                 adjacency_counts: torch.Tensor) -> dict:
    """The index tensors of a padded batch's real faces, where the models pack them:

    - ``face_index (N,)``: each real face's row in the ``(B * F)`` flattened batch, row-major
      (``x.flatten(0, 1)[face_index]`` is ``x[face_mask]``);
    - ``corner_vertex (3N,)``: each real corner's vertex, numbered ``0..U-1`` over the batch in
      the order of mesh-major vertex ids (``torch.unique``'s inverse), and ``vertex_uses (U,)``:
      the corners at each (the quantizer averages over them);
    - ``edge_index (2, 2E)``: the edge-sharing face graph over packed faces
      (:func:`~meshgpt_model.nn.encoder.batch_face_graph`).

    All int64. Shapes of the inputs as :func:`collate_meshes` returns them."""
    from meshgpt_model.nn.encoder import batch_face_graph

    face_index = face_mask.reshape(-1).nonzero().squeeze(1)  # (N,)
    ids = torch.arange(faces.shape[0])[:, None, None] * vertices.shape[1] + faces  # (B, F, 3)
    corners = ids.flatten(0, 1).index_select(0, face_index).reshape(-1)  # (3N,)
    used, corner_vertex = torch.unique(corners, return_inverse=True)
    return {
        "face_index": face_index,
        "corner_vertex": corner_vertex,
        "vertex_uses": torch.bincount(corner_vertex, minlength=len(used)),
        "edge_index": batch_face_graph(face_mask, adjacency, adjacency_counts),
    }


def collate_meshes(items: list[dict]) -> dict:
    """Pad a batch: ``vertices (B, Vmax, 3)``, ``faces (B, Fmax, 3)``, ``adjacency (B, Emax, 2)``
    filled with -1 past each mesh's length, plus ``vertex_counts``, ``face_counts``,
    ``adjacency_counts`` (B,), ``face_mask (B, Fmax)`` bool, ``index (B,)`` and, when the items
    carry it, ``draw (B,)``.

    Also what the models would otherwise find out from the data on the device (each such read
    makes a GPU wait for the host, meshgpt_model.train.syncs), computed here on the CPU:
    ``packed`` (see :func:`packed_batch`) and ``sizes``, plain numbers: ``faces`` (a list, each
    mesh's face count), ``max_coordinate`` (the largest vertex coordinate, -1 for none),
    ``index`` and, with draws, ``draw`` (lists: ``index`` and ``draw`` as numbers)."""

    def pad(key: str, width: int) -> tuple[torch.Tensor, torch.Tensor]:
        counts = torch.tensor([len(item[key]) for item in items], dtype=torch.int64)
        out = torch.full((len(items), int(counts.max()) if len(items) else 0, width), PAD, dtype=torch.int64)
        for b, item in enumerate(items):
            out[b, : len(item[key])] = item[key]
        return out, counts

    vertices, vertex_counts = pad("vertices", 3)
    faces, face_counts = pad("faces", 3)
    adjacency, adjacency_counts = pad("adjacency", 2)
    face_mask = torch.arange(faces.shape[1])[None, :] < face_counts[:, None]
    extra = {"draw": torch.tensor([item["draw"] for item in items], dtype=torch.int64)} if items and "draw" in items[0] else {}
    sizes = {"faces": face_counts.tolist(), "max_coordinate": int(vertices.max()) if vertices.numel() else -1,
             "index": [int(item["index"]) for item in items]}
    if extra:
        sizes["draw"] = extra["draw"].tolist()
    return {
        "packed": packed_batch(vertices, faces, face_mask, adjacency, adjacency_counts),
        "sizes": sizes,
        "vertices": vertices,
        "faces": faces,
        "adjacency": adjacency,
        "vertex_counts": vertex_counts,
        "face_counts": face_counts,
        "adjacency_counts": adjacency_counts,
        "face_mask": face_mask,
        "index": torch.tensor([item["index"] for item in items], dtype=torch.int64),
        **extra,
    }
