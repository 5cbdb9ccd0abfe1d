"""A small stand-in model for testing the training machinery (the real models have their own
tests): it predicts each face's 9 coordinates from its vertex tokens, with dropout so that the
RNG state matters for exact resume; and the dataset item the model tests build from a trimesh
mesh."""

import numpy as np
import torch
import trimesh
from torch import nn

from meshgpt_data.mesh.quantize import face_adjacency, quantize_mesh


class CoordinateModel(nn.Module):
    def __init__(self, width: int = 16):
        super().__init__()
        self.embed = nn.Embedding(128, width)
        self.drop = nn.Dropout(0.2)
        self.head = nn.Linear(9 * width, 9 * 128)

    def forward(self, batch: dict) -> dict:
        faces, mask = batch["faces"].clamp(min=0), batch["face_mask"]
        b = torch.arange(faces.shape[0])[:, None, None]
        coords = batch["vertices"].clamp(min=0)[b, faces]  # (B, F, 3, 3)
        x = self.drop(self.embed(coords).flatten(2))  # (B, F, 9 * width)
        logits = self.head(x).view(*faces.shape[:2], 9, 128)
        target = coords.flatten(2)  # (B, F, 9)
        loss = nn.functional.cross_entropy(logits[mask].reshape(-1, 128), target[mask].reshape(-1))
        hit = (logits.argmax(-1) == target).all(-1)[mask].float().mean()
        return {"loss": loss, "triangle_accuracy": hit}


def trimesh_item(mesh: trimesh.Trimesh, index: int = 0) -> dict:
    """A dataset item made the way the tokenize stage makes one: canonical frame, quantized,
    canonical order, edge adjacency."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    v = (v - (v.max(0) + v.min(0)) / 2) / (v.max(0) - v.min(0)).max()
    q, f = quantize_mesh(v, mesh.faces)
    return {
        "vertices": torch.from_numpy(q.astype(np.int64)),
        "faces": torch.from_numpy(f.astype(np.int64)),
        "adjacency": torch.from_numpy(face_adjacency(f).astype(np.int64)),
        "index": index,
    }
