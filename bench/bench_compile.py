"""CPU (or CUDA) speed-up of ``--compile``: training steps of the tiny (or given) presets, eager vs
``nn.Module.compile`` of the parts :func:`meshgpt_model.train.device.compile_model` compiles.

    python bench/bench_compile.py [--device cpu] [--gpt-preset tiny] [--ae-preset tiny] [--steps 8] [--warmup 3]

Fixed shapes (GPT: random codes, batch x tokens; autoencoder: the synthetic tori of
bench/gpu_check.py), so the compiled graphs are built once; the first ``--warmup`` steps (compile
time included) are reported separately, then the median of ``--steps`` timed steps. One JSON line
per model.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from common import timed_steps  # noqa: E402  (also puts the repository on sys.path)


def timed(model, loss_fn, device, warmup: int, steps: int) -> tuple[float, float]:
    from meshgpt_model.train.config import TrainConfig
    from meshgpt_model.train.optim import build_optimizer

    opt = build_optimizer(model, TrainConfig(lr=1e-4), device)
    first, times, _ = timed_steps(model, loss_fn, opt, device, steps, warmup=warmup)
    return sum(first), float(np.median(times))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--gpt-preset", default="tiny")
    p.add_argument("--ae-preset", default="tiny")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--tokens", type=int, default=512)
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--models", default="gpt,autoencoder")
    args = p.parse_args()
    from common import synthetic_meshes

    from meshgpt_model.nn.autoencoder import AutoencoderConfig, MeshAutoencoder
    from meshgpt_model.nn.gpt import GPT, GPTConfig
    from meshgpt_model.train.data import collate_meshes
    from meshgpt_model.train.device import compile_model

    device = torch.device(args.device)
    for name in args.models.split(","):
        row = {"model": name, "device": str(device), "threads": torch.get_num_threads()}
        for compiled in (False, True):
            torch.manual_seed(0)
            if name == "gpt":
                config = GPTConfig.preset(args.gpt_preset)
                model = GPT(config, code_embeddings=torch.randn(config.vocab_size - 1, config.code_dim)).to(device).train()
                tokens = torch.randint(0, config.vocab_size - 1, (args.batch, min(args.tokens, config.context_length)), device=device)
                loss_fn, unit, per_step = (lambda m: m(tokens, tokens)[1]), "tokens_per_s", tokens.numel()
                row["preset"] = args.gpt_preset
            else:
                model = MeshAutoencoder(AutoencoderConfig.preset(args.ae_preset)).to(device).train()
                batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in collate_meshes(synthetic_meshes(args.batch)).items()}
                loss_fn, unit, per_step = (lambda m: m(batch)["loss"]), "faces_per_s", int(batch["face_mask"].sum())
                row["preset"] = args.ae_preset
            if compiled and not compile_model(model, device):
                row["compiled"] = "unavailable"
                break
            warm, step = timed(model, loss_fn, device, args.warmup, args.steps)
            key = "compiled" if compiled else "eager"
            row[key] = {"seconds_per_step_median": round(step, 4), unit: round(per_step / step, 1),
                        "warmup_seconds": round(warm, 1)}
        if isinstance(row.get("compiled"), dict):
            row["speedup"] = round(row["eager"]["seconds_per_step_median"] / row["compiled"]["seconds_per_step_median"], 3)
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
