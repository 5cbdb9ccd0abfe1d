"""GPT benchmarks: training tokens/s, sampling tokens/s with and without the KV cache, memory.

    python bench/bench_gpt.py [--presets tiny,paper] [--train-tokens 1536] [--sample-tokens 240] [--device auto]

Random code sequences over a 16384-code vocabulary (the codes' values do not change the cost).
Seconds per mesh are derived from the measured sampling rate for an 800-face mesh (4,801
tokens with END; the paper's context holds 767 faces) and labelled as derived.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import torch

from common import timed_steps

from meshgpt_model.nn.gpt import GPT, GPTConfig


def bench(preset: str, args) -> dict:
    device = torch.device(args.device if args.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu"))
    torch.manual_seed(0)
    config = GPTConfig.preset(preset)
    table = torch.randn(config.vocab_size - 1, config.code_dim)
    model = GPT(config, code_embeddings=table).to(device)
    t = min(args.train_tokens, config.context_length)
    tokens = torch.randint(0, config.vocab_size - 1, (args.batch, t), device=device)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else torch.autocast("cpu", enabled=False)
    _, times, _ = timed_steps(model, lambda m: m(tokens, tokens)[1], opt, device, args.steps, warmup=1, autocast=autocast)
    train_rate = args.batch * t / min(times)
    model.eval()
    rates = {}
    for cache in (True, False):
        g = torch.Generator(device=device).manual_seed(0)
        s = time.perf_counter()
        with torch.no_grad(), autocast:
            seqs = model.generate(1, args.sample_tokens, temperature=1.0, use_cache=cache, generator=g)
        elapsed = time.perf_counter() - s
        rates["with_cache" if cache else "without_cache"] = round(len(seqs[0]) / elapsed, 1)
    mesh_tokens = 800 * config.tokens_per_face + 1
    return {
        "preset": preset, "device": str(device), "parameters": model.num_parameters(),
        "train_tokens_per_s": round(train_rate), "train_batch": [args.batch, t],
        "sample_tokens_per_s": rates, "sampled_tokens": args.sample_tokens,
        "derived_seconds_per_800_face_mesh_with_cache": round(mesh_tokens / rates["with_cache"], 1),
        "peak_memory_mb": round(torch.cuda.max_memory_allocated() / 2**20) if device.type == "cuda"
        else round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
        "memory_kind": "CUDA max allocated" if device.type == "cuda" else "process max RSS",
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", default="tiny,paper")
    p.add_argument("--train-tokens", type=int, default=1536)
    p.add_argument("--sample-tokens", type=int, default=240)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--steps", type=int, default=2)
    p.add_argument("--device", default="auto")
    args = p.parse_args()
    for preset in args.presets.split(","):
        print(json.dumps(bench(preset, args)), flush=True)


if __name__ == "__main__":
    main()
