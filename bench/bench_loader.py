"""Input pipeline: augmented meshes/s that the trainer's loader delivers with 0, 1 and 2
DataLoader workers, and a FLOPs projection of the rate a paper-preset H100 step would consume.

    python bench/bench_loader.py [--workers 0,1,2] [--batches 40] [--batch-size 8] [--data TOKENIZED]

Measured: the Trainer's own batch iterator (:meth:`Trainer._batches`, augmentation on: random
decimation variant, scale, shift, re-quantize, re-order, adjacency) over the sample dataset
(3 shapes x their variants, built here with Blender unless ``--data`` is given), after one warm-up
batch. Projected, not measured: meshes/s = meshes per step / step time, the step time from the
paper models' training FLOPs (6 N per face or token, plus attention for the GPT) at an assumed
``--mfu`` of the H100's dense bf16 peak (989 TFLOP/s), for meshes of ``--faces`` faces.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def measure(data: Path, workers: int, batches: int, batch_size: int) -> dict:
    from meshgpt_model.train.data import MeshTokenDataset, collate_meshes
    from meshgpt_model.train.config import TrainConfig
    from meshgpt_model.train.loop import Trainer

    dataset = MeshTokenDataset(data, augment=True, seed=0)
    cfg = TrainConfig(batch_size=batch_size, grad_accum=1, device="cpu", num_workers=workers)
    with tempfile.TemporaryDirectory() as out:
        trainer = Trainer(torch.nn.Linear(1, 1), {}, dataset, collate_meshes, out, cfg, progress=False)
        it = trainer._batches()
        first = next(it)  # worker start-up, first files opened
        t = time.perf_counter()
        faces = 0
        for _ in range(batches):
            faces += int(next(it)["face_mask"].sum())
        seconds = time.perf_counter() - t
        it.close()
    del first
    return {"workers": workers, "meshes_per_s": round(batches * batch_size / seconds, 1),
            "faces_per_s": round(faces / seconds), "batches": batches, "batch_size": batch_size,
            "dataset_meshes": len(dataset)}


def projection(faces: int, mfu: float, peak: float = 989e12) -> dict:
    from meshgpt_model.nn.autoencoder import AutoencoderConfig, MeshAutoencoder
    from meshgpt_model.nn.gpt import GPT, GPTConfig

    ae = MeshAutoencoder(AutoencoderConfig.preset("paper"))
    ae_flops = 6.0 * ae.num_parameters() * faces  # per mesh
    config = GPTConfig.preset("paper")
    gpt = GPT(config, code_embeddings=torch.zeros(config.vocab_size - 1, config.code_dim))
    n = sum(p.numel() for p in gpt.parameters() if p.requires_grad)
    tokens = min(faces * config.codes_per_face + 2, config.context_length)
    gpt_flops = gpt.flops_per_token() * tokens
    rate = mfu * peak
    return {
        "kind": "projection from FLOPs, not a measurement",
        "assumed": {"device": "H100 SXM", "peak_bf16_flops": peak, "mfu": mfu, "faces_per_mesh": faces,
                    "effective_batch_meshes": 64},
        "autoencoder": {"parameters": ae.num_parameters(), "flops_per_mesh": ae_flops,
                        "meshes_per_s_needed": round(rate / ae_flops, 1),
                        "step_s": round(64 * ae_flops / rate, 4)},
        "gpt": {"parameters": n, "tokens_per_mesh": tokens, "flops_per_mesh": gpt_flops,
                "meshes_per_s_needed": round(rate / gpt_flops, 1), "step_s": round(64 * gpt_flops / rate, 4)},
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workers", default="0,1,2")
    p.add_argument("--batches", type=int, default=40)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--faces", type=int, default=800, help="Faces per mesh in the projection (the dataset's limit).")
    p.add_argument("--mfu", type=float, default=0.4, help="Assumed model FLOPs utilisation in the projection.")
    args = p.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            from bench_autoencoder import sample_tokenized

            data = sample_tokenized(Path(tmp))
        for w in args.workers.split(","):
            print(json.dumps({"benchmark": "loader", **measure(data, int(w), args.batches, args.batch_size)}), flush=True)
    print(json.dumps({"benchmark": "loader_projection", **projection(args.faces, args.mfu)}), flush=True)


if __name__ == "__main__":
    main()
