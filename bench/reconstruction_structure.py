"""How valid are an autoencoder's reconstructions? The ceiling a learned-token GPT's samples can
reach: each mesh of a split is encoded, its own codes decoded, and the decoded soup scored by the
same structure check as generated samples (meshgpt_data.mesh.structure.soup_structure: ended,
>= 4 faces, no face repeating a vertex, no duplicate face, >= 80 % of edge uses on two-face edges
after the 1 % close-vertex merge). Prints one JSON object.

    python bench/reconstruction_structure.py AE_RUN --data TOKENIZED [--split test] [--threads 1]
"""

from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path


def reconstruction_structure(run: Path, data: Path, split: str = "test", batch_size: int = 16) -> dict:
    import numpy as np

    from meshgpt_data.formats.tokenized import TokenizedDataset
    from meshgpt_data.mesh.quantize import dequantize
    from meshgpt_data.mesh.structure import soup_structure
    from meshgpt_model.nn.autoencoder import MeshAutoencoder
    from meshgpt_model.train.autoencoder_run import checkpoint_of, decoded_meshes

    model = MeshAutoencoder.load(checkpoint_of(run), "cpu")
    model.eval()
    dataset = TokenizedDataset(data, split=split)
    reasons: collections.Counter = collections.Counter()
    wrong: collections.Counter = collections.Counter()
    shares = []
    for mesh, c in decoded_meshes(model, dataset, batch_size):
        s = soup_structure(dequantize(c.reshape(-1, 3), dataset.levels).reshape(-1, 3, 3), ended=True)
        reasons["valid" if s["valid"] else s["reason"]] += 1
        shares.append(s["manifold_edge_share"])
        wrong[int((~(c == mesh.vertices[mesh.faces].reshape(-1, 9)).all(-1)).sum())] += 1
    n = len(shares)
    return {"run": str(run), "data": str(data), "split": split, "meshes": n,
            "valid_share": reasons["valid"] / n if n else None, "reasons": dict(reasons),
            "manifold_edge_share_median": float(np.median(shares)) if n else None,
            "meshes_by_wrong_faces": {str(k): wrong[k] for k in sorted(wrong)}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path, help="an autoencoder run (or its checkpoint/)")
    p.add_argument("--data", type=Path, required=True, help="its tokenized dataset")
    p.add_argument("--split", default="test", choices=["train", "test", "pretrain"])
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    print(json.dumps(reconstruction_structure(args.run, args.data, args.split)))


if __name__ == "__main__":
    main()
