"""Prefixes for the GPT: the first faces of training shapes (the authors' prompted inference) and
the encoded faces of a partial mesh (shape completion)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..train.data import MeshTokenDataset, collate_meshes, mesh_item
from ..train.device import resolve_device
from ..train.gpt_run import MeshGPTRun


def training_prompts(model: MeshGPTRun, data: str | Path, num: int, faces: int, seed: int = 0,
                     splits=("train", "pretrain")) -> list[dict]:
    """``num`` prompts for the authors' inference: each the tokens of the first ``faces`` faces of
    a training mesh (its stored selected variant, un-augmented, encoded as in training), the
    meshes drawn with replacement from ``seed``. Returns ``{"id", "faces", "tokens"}`` per prompt;
    a mesh with no more than ``faces`` faces gives all but its last face."""
    if faces < 1:
        raise ValueError("prompt_faces must be at least 1")
    dataset = MeshTokenDataset(data, split=list(splits))
    if len(dataset) == 0:
        raise ValueError(f"{data} has no meshes in splits {list(splits)} to prompt with")
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(dataset), size=num)
    device = next(model.parameters()).device
    cache: dict[int, list[int]] = {}
    prompts = []
    for i in picks.tolist():
        if i not in cache:
            batch = collate_meshes([dataset[i]])
            batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
            cache[i] = [int(t) for t in model.sequences(batch)[0].tolist()]
        tokens = cache[i]
        n = min(faces, len(tokens) // model.per_face - 1)
        if n < 1:
            raise ValueError(f"training mesh {dataset.data[i].id} has a single face: nothing to prompt with")
        prompts.append({"id": dataset.data[i].id, "faces": n, "tokens": tokens[: n * model.per_face]})
    return prompts


def partial_prefix(run: str | Path, mesh_path: str | Path, up_axis: str = "y", device: str = "auto") -> list[int]:
    """The token prefix of a partial mesh: normalise, order, encode (whole faces)."""
    from meshgpt_data.mesh.quantize import face_adjacency, quantize_mesh
    from meshgpt_data.mesh.reading import load_clean_mesh

    model = MeshGPTRun.load(run, resolve_device(device))
    v, f, _ = load_clean_mesh(mesh_path, up_axis=up_axis)
    q, qf = quantize_mesh(v, f, model.levels)
    batch = collate_meshes([mesh_item(q, qf, face_adjacency(qf))])
    batch = {k: v.to(next(model.parameters()).device) if torch.is_tensor(v) else v for k, v in batch.items()}
    return [int(x) for x in model.sequences(batch)[0].tolist()]
