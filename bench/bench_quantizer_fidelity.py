"""Does the training-mode quantizer hand the decoder the vectors it selected?

    python bench/bench_quantizer_fidelity.py [--codes 2048] [--vectors 2000] [--dim 192] [--steps 40]

Feeds ``--vectors`` random vertex features per step (one corner per vertex) to a
``VertexResidualQuantizer`` in train mode (EMA, dead-code re-seeding, stochastic codes: the paper
preset's settings) and prints, at a few steps, the fraction of vertices whose quantized output
differs by more than 1 % (relative L2) from the sum of the returned codes' vectors in the codebook
as it was *before* the call (``vertices_off_by_more_than_1pct``; before the first fix the
library's post-update vectors leaked in), and from the library's own quantized output, which it
builds from each level's vectors at that level's selection (``vs_library``: a code re-seeded
between two levels' selections shows here, not in the first figure).
"""

from __future__ import annotations

import argparse
import json

import torch

from meshgpt_model.nn.quantizer import VertexResidualQuantizer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--codes", type=int, default=2048)
    ap.add_argument("--vectors", type=int, default=2000)
    ap.add_argument("--dim", type=int, default=192)
    ap.add_argument("--steps", type=int, default=40)
    args = ap.parse_args()
    torch.manual_seed(0)
    q = VertexResidualQuantizer(args.dim, args.codes, 2, 0.99, 0.1, True, 10, 0.1).train()
    ids = torch.arange(args.vectors).repeat_interleave(3).reshape(-1, 3)  # 3 corners of one vertex
    library = []
    forward = q.rvq.forward
    q.rvq.forward = lambda *a, **k: library.append(forward(*a, **k)) or library[-1]
    for step in range(1, args.steps + 1):
        x = torch.randn(args.vectors, args.dim) + 0.1 * step  # a drifting distribution keeps the EMA moving
        corners = x[:, None, :].expand(-1, 3, -1).contiguous()
        if step > 1:
            before = q.codebook.detach().clone()
        out, codes, _ = q(corners, ids)
        theirs = library[-1][0][0].detach()  # (V, dim)
        off = (out[:, 0].detach() - theirs).norm(dim=1) / theirs.norm(dim=1).clamp_min(1e-12)
        vs_library = round(float((off > 0.01).float().mean()), 4)
        if step == 1:
            print(json.dumps({"step": step, "vs_library": vs_library}), flush=True)
            continue  # k-means initialisation happens inside the first call
        ref = before[codes[:, 0, 0]] + before[codes[:, 0, 1]]  # (V, dim)
        got = out[:, 0].detach()
        rel = (got - ref).norm(dim=1) / ref.norm(dim=1).clamp_min(1e-12)
        if step in (2, 5, 10, 20, 39, args.steps):
            print(json.dumps({"step": step, "vertices_off_by_more_than_1pct": round(float((rel > 0.01).float().mean()), 4),
                              "max_relative_error": float(rel.max()), "vs_library": vs_library}), flush=True)


if __name__ == "__main__":
    main()
