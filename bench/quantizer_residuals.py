"""How much of the encoder's vertex features a trained autoencoder's quantizer leaves unquantized,
level by level, over a split (docs/tiny_preset.md, second round):

    python bench/quantizer_residuals.py RUN --data runs/mini/tokenized [--split train]

For every vertex feature z (the corner features averaged per vertex, as the quantizer sees them)
it takes the nearest codebook vector level by level, as eval mode does, and prints one JSON
line: the residual energy sum ||r_d||^2 / sum ||z||^2 after each level d, the distinct code
tuples over the split's corners and the corner count. The nearest-code search here is its own
(torch.cdist), not the quantizer's, so the figures check the model rather than repeat it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def residuals(run: Path, data: Path, split: str, batch_size: int = 16) -> dict:
    import torch

    from meshgpt_model.nn.autoencoder import MeshAutoencoder, corner_vertex_ids
    from meshgpt_model.train.autoencoder_run import checkpoint_of
    from meshgpt_model.train.data import MeshTokenDataset, collate_meshes

    ae = MeshAutoencoder.load(checkpoint_of(run))
    q = ae.quantizer
    codebook = q.codebook.detach()
    dataset = MeshTokenDataset(data, split=split)
    if len(dataset) == 0:
        raise SystemExit(f"{data} has no meshes in split {split!r}")
    energy = torch.zeros(q.depth + 1, dtype=torch.float64)
    tuples, corners = [], 0
    with torch.no_grad():
        for start in range(0, len(dataset), batch_size):
            batch = ae._prepare(collate_meshes([dataset[i] for i in range(start, min(start + batch_size, len(dataset)))]))
            z, corner_to_vertex = q.vertex_means(ae._encode(batch).reshape(-1, 3, q.dim), corner_vertex_ids(batch))
            r, codes = z.double(), []
            energy[0] += float((r ** 2).sum())
            for level in range(q.depth):
                nearest = torch.cdist(r, codebook.double()).argmin(1)  # (U,)
                r = r - codebook.double()[nearest]
                energy[level + 1] += float((r ** 2).sum())
                codes.append(nearest)
            tuples.append(torch.stack(codes, 1)[corner_to_vertex])  # (3N, depth)
            corners += len(corner_to_vertex)
    return {
        "run": str(run), "split": split, "levels": q.depth, "codebook_size": q.codebook_size,
        "residual_energy": [round(float(e / energy[0]), 4) for e in energy[1:]],
        "distinct_code_tuples": int(len(torch.unique(torch.cat(tuples), dim=0))), "corners": corners,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="An autoencoder run (or its checkpoint directory).")
    ap.add_argument("--data", type=Path, required=True, help="A tokenized dataset.")
    ap.add_argument("--split", default="train")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    print(json.dumps(residuals(args.run, args.data, args.split)))


if __name__ == "__main__":
    main()
