"""Training speed and memory of our autoencoder against lucidrains' meshgpt-pytorch
MeshAutoencoder at matched sizes, on the same batch, each configuration in a fresh process.

    # 1. in this project's environment: write the batch (the sample tree's first N meshes)
    python bench/compare_lucidrains.py prepare --out /tmp/ae_batch.npz [--meshes 8]
    # 2. in an environment holding both packages (meshgpt-pytorch pulls its own dependencies;
    #    this repository on PYTHONPATH provides ours), run the matrix:
    PYTHONPATH=. python bench/compare_lucidrains.py matrix --batch /tmp/ae_batch.npz

Matched sizes: lucidrains' encoder (SAGEConv widths 64-128-256-256-576 for "paper"), residual VQ
(use_residual_lfq=False: the paper's RVQ, depth 2, codebook 16384 x 192) and a ResNet decoder with
the same per-block widths as ours; its attention layers off (the paper has none). Its face graph
is derived by its own code from the faces (its default use), ours comes with the data.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SIZES = {
    "tiny": {"encoder": (32, 64, 96), "code_dim": 32, "codebook": 256, "decoder": (64, 64, 64, 64)},
    "paper": {
        "encoder": (64, 128, 256, 256, 576),
        "code_dim": 192,
        "codebook": 16384,
        "decoder": (512,) * 3 + (384,) * 4 + (384,) * 6 + (320,) * 3,
    },
}


def prepare(args) -> None:
    import tempfile

    import torch  # noqa: F401

    from bench_autoencoder import batch_of, sample_tokenized

    with tempfile.TemporaryDirectory() as tmp:
        batch = batch_of(sample_tokenized(Path(tmp)), args.meshes, "cpu")
    np.savez(args.out, **{k: v.numpy() for k, v in batch.items() if hasattr(v, "numpy")})
    print(f"wrote {args.out}: {int(batch['face_counts'].sum())} faces in {len(batch['face_counts'])} meshes")


def run_one(args) -> None:
    import torch

    if args.impl == "ours":
        from meshgpt_model.nn.autoencoder import AutoencoderConfig, MeshAutoencoder
    else:
        from meshgpt_pytorch import MeshAutoencoder as Lucid
    # peak RSS after the imports (lucidrains' package imports transformers and open_clip too):
    # the training's own memory is the peak above this
    baseline = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    torch.manual_seed(0)
    z = np.load(args.batch)
    batch = {k: torch.from_numpy(z[k]) for k in z.files}
    faces_total = int(batch["face_counts"].sum())
    size = SIZES[args.size]
    if args.impl == "ours":
        model = MeshAutoencoder(AutoencoderConfig.preset(args.size))

        def step():
            return model(batch)["loss"]
    else:
        model = Lucid(
            num_discrete_coors=128,
            encoder_dims_through_depth=size["encoder"],
            decoder_dims_through_depth=size["decoder"],
            dim_codebook=size["code_dim"],
            codebook_size=size["codebook"],
            num_quantizers=2,
            use_residual_lfq=False,
            attn_encoder_depth=0,
            attn_decoder_depth=0,
        )
        # its inputs: float vertices in its coordinate range (-1, 1), faces padded with -1
        vertices = (batch["vertices"].float() + 0.5) / 128 * 2 - 1
        vertices[batch["vertices"] < 0] = 0
        faces = batch["faces"]

        def step():
            return model(vertices=vertices, faces=faces)

    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    times = []
    for i in range(args.steps + 1):
        t = time.perf_counter()
        loss = step()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i:  # the first step (k-means init, allocation) is not timed
            times.append(time.perf_counter() - t)
    per_step = float(np.median(times))
    print(json.dumps({
        "impl": args.impl, "size": args.size, "parameters": sum(p.numel() for p in model.parameters()),
        "faces_per_step": faces_total, "seconds_per_step": round(per_step, 4),
        "faces_per_second": round(faces_total / per_step), "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
        "peak_rss_above_imports_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - baseline),
        "torch": torch.__version__, "threads": torch.get_num_threads(),
    }))


def matrix(args) -> None:
    rows = []
    for size in args.sizes.split(","):
        for impl in ("ours", "lucidrains"):
            cmd = [sys.executable, __file__, "run", "--impl", impl, "--size", size, "--batch", str(args.batch), "--steps", str(args.steps)]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            line = [x for x in proc.stdout.splitlines() if x.startswith("{")]
            rows.append(json.loads(line[-1]) if line else {"impl": impl, "size": size, "error": proc.stderr[-800:]})
            print(json.dumps(rows[-1]), flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    a = sub.add_parser("prepare")
    a.add_argument("--out", type=Path, required=True)
    a.add_argument("--meshes", type=int, default=8)
    for name in ("run", "matrix"):
        b = sub.add_parser(name)
        b.add_argument("--batch", type=Path, required=True)
        b.add_argument("--steps", type=int, default=3)
        if name == "run":
            b.add_argument("--impl", choices=["ours", "lucidrains"], required=True)
            b.add_argument("--size", choices=list(SIZES), required=True)
        else:
            b.add_argument("--sizes", default="tiny,paper")
    args = p.parse_args()
    {"prepare": prepare, "run": run_one, "matrix": matrix}[args.what](args)


if __name__ == "__main__":
    main()
