"""Autoencoder benchmarks: overfitting a handful of meshes, and training throughput.

    python bench/bench_autoencoder.py overfit [--meshes 4] [--target 0.95] [--max-steps 3000]
    python bench/bench_autoencoder.py throughput [--presets tiny,paper] [--steps 5] [--device auto]

Both build the bundled sample tree's tokenized dataset when no --data is given. Figures are what
this run measured; nothing is extrapolated.
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from common import sample_tokenized, timed_steps


def batch_of(data: Path, n: int, device):
    from meshgpt_data.formats.tokenized import TokenizedDataset
    from meshgpt_model.train.data import collate_meshes, mesh_item

    ds = TokenizedDataset(data)
    batch = collate_meshes([mesh_item(ds[i].vertices, ds[i].faces, ds[i].adjacency, i) for i in range(min(n, len(ds)))])
    return {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}


def overfit(args, data: Path) -> dict:
    from meshgpt_model.nn.autoencoder import AutoencoderConfig, MeshAutoencoder

    torch.manual_seed(0)
    device = torch.device(args.device if args.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu"))
    batch = batch_of(data, args.meshes, device)
    model = MeshAutoencoder(AutoencoderConfig.preset("tiny")).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr)
    start, acc, step = time.perf_counter(), 0.0, 0
    history = []
    while step < args.max_steps:
        model.train()
        out = model(batch)
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        opt.step()
        step += 1
        if step % 25 == 0:
            model.eval()
            with torch.no_grad():
                acc = float(model(batch)["triangle_accuracy"])
            history.append((step, round(time.perf_counter() - start, 1), round(acc, 4)))
            if acc >= args.target:
                break
    return {
        "benchmark": "overfit", "preset": "tiny", "meshes": int(batch["face_mask"].shape[0]),
        "faces": int(batch["face_counts"].sum()), "device": str(device), "steps": step,
        "seconds": round(time.perf_counter() - start, 1), "triangle_accuracy_eval": acc,
        "reached_target": acc >= args.target, "target": args.target, "history": history,
    }


def throughput(args, data: Path) -> list[dict]:
    from meshgpt_model.nn.autoencoder import AutoencoderConfig, MeshAutoencoder

    device = torch.device(args.device if args.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu"))
    batch = batch_of(data, args.meshes, device)
    faces = int(batch["face_counts"].sum())
    results = []
    for preset in args.presets.split(","):
        torch.manual_seed(0)
        model = MeshAutoencoder(AutoencoderConfig.preset(preset)).to(device).train()
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        autocast = torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else torch.autocast("cpu", enabled=False)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
        # the first step (k-means init, allocations) is not timed
        _, times, _ = timed_steps(model, lambda m: m(batch)["loss"], opt, device, args.steps, warmup=1, autocast=autocast)
        per_step = float(np.median(times))
        results.append({
            "benchmark": "throughput", "preset": preset, "device": str(device), "parameters": model.num_parameters(),
            "meshes_per_step": int(batch["face_mask"].shape[0]), "faces_per_step": faces,
            "seconds_per_step_median": round(per_step, 4), "faces_per_second": round(faces / per_step),
            "peak_memory_mb": round(torch.cuda.max_memory_allocated() / 2**20) if device.type == "cuda"
            else round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
            "memory_kind": "CUDA max allocated" if device.type == "cuda" else "process max RSS",
            "threads": torch.get_num_threads(),
        })
    return results


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["overfit", "throughput"])
    p.add_argument("--data", type=Path)
    p.add_argument("--meshes", type=int, default=4)
    p.add_argument("--target", type=float, default=0.95)
    p.add_argument("--max-steps", type=int, default=3000)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--presets", default="tiny,paper")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--device", default="auto")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data or sample_tokenized(Path(tmp))
        report = overfit(args, data) if args.what == "overfit" else throughput(args, data)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
