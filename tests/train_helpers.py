"""A small stand-in model for testing the training machinery (the real models have their own
tests): it predicts each face's 9 coordinates from its vertex tokens, with dropout so that the
RNG state matters for exact resume."""

import torch
from torch import nn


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
