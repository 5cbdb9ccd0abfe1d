"""KV-cache reorder cost in beam search: the old whole-buffer copy against the filled-columns copy.

    python bench/bench_beam.py [--layers 2] [--beams 6] [--filled 64,1152,4608] [--repeats 5] [--device auto] [--threads 1]

Buffers are the paper preset's (16 heads, 48 per head, 4,608 columns, fp32 as on the CPU; bf16
under CUDA autocast halves the bytes) for ``--layers`` layers; the paper's 24 layers cost 24 /
``--layers`` times the per-call time printed (each layer's keys and values are copied the same
way), and that figure is printed as derived. Each call reorders beams ``[5, 0, 1, 2, 3, 3]``-style
rows (same row count: the common case after the first beam step).
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from meshgpt_model.nn.caches import KVCache
from meshgpt_model.nn.gpt import GPTConfig


def old_reorder(cache: KVCache, index: torch.Tensor) -> None:
    """The earlier reorder: every preallocated column of every layer copied."""
    for buffers in (cache.keys, cache.values):
        for i, x in enumerate(buffers):
            if x is not None:
                buffers[i] = x.index_select(0, index)


def timed(fn, cache: KVCache, index: torch.Tensor, repeats: int, device: torch.device) -> float:
    fn(cache, index)  # warm-up (allocator)
    if device.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(repeats):
        fn(cache, index)
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t) / repeats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--layers", type=int, default=2)
    ap.add_argument("--beams", type=int, default=6)
    ap.add_argument("--filled", default="64,1152,4608")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=1, help="CPU threads (1: stable figures on a shared machine).")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device if args.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu"))
    paper = GPTConfig.preset("paper")
    hs = paper.n_embd // paper.n_head
    index = torch.tensor([(i + 1) % args.beams for i in range(args.beams)], device=device)
    for filled in (int(x) for x in args.filled.split(",")):
        row = {"device": str(device), "layers": args.layers, "beams": args.beams, "filled": filled,
               "buffer_mb_per_layer": round(2 * args.beams * paper.n_head * paper.context_length * hs * 4 / 2**20, 1)}
        for name, fn in (("old_whole_buffer", old_reorder), ("new_filled_only", KVCache.reorder)):
            cache = KVCache(args.layers, paper.context_length)
            k = torch.randn(args.beams, paper.n_head, filled, hs, device=device)
            for layer in range(args.layers):
                cache.update(layer, k, k)
            cache.advance(filled)
            seconds = timed(fn, cache, index, args.repeats, device)
            row[f"{name}_ms"] = round(1000 * seconds, 3)
            row[f"{name}_ms_24_layers_derived"] = round(1000 * seconds * 24 / args.layers, 2)
            del cache, k
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
