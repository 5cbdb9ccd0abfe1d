"""The prepared device check: everything the CUDA path needs measured, in one run.

    python bench/gpu_check.py [--quick] [--device auto] [--out check.json]

Prints one JSON object (and writes it to ``--out``, or ``$OUT/gpu_check.json`` when ``$OUT`` is
set). Sections, each timed and isolated (a failing section records ``{"error": ...}`` and the
rest still run):

- ``env``: device, torch / CUDA / cuDNN / triton versions, bf16 support.
- ``autoencoder``: the paper autoencoder (``--quick``: tiny) on a fixed batch of real meshes:
  steps/s, faces/s, peak memory; loss after N steps in bf16 and in fp32 from the same start.
- ``gpt``: the paper GPT (context 4608; ``--quick``: tiny) on full-context random code
  sequences: tokens/s, MFU (nanoGPT's FLOPs estimate over the device's dense bf16 peak), peak
  memory, eager and ``torch.compile``.
- ``syncs``: host-device waits per training step of the Trainer (autoencoder and GPT, paper
  presets on small meshes; ``--quick``: tiny), the project's and the quantizer library's apart.
- ``sampling``: tokens/s with the KV cache for batch 1 and 32, from a checkpoint: fp32 weights
  under autocast, and bf16 weights (``bf16_weights``: ``sample --precision bf16``, the CUDA default).
- ``chamfer``: the Chamfer matrices of 200 x 200 random point clouds on the device and on the
  CPU (``--quick``: 8 x 8), largest relative difference (float32 agreement expected).
- ``ddp``: a one-process DistributedDataParallel start-up (NCCL on CUDA, gloo on CPU) in a
  subprocess: init time and one all-reduced step.
- ``resume``: 2 training steps in one go against 1 + resume + 1, on the device: largest weight
  difference (0 where the kernels are deterministic; CUDA's atomics may leave float noise).
- ``gpt_hierarchical``: the ``gpt`` section for the hierarchical GPT on the paper's sizes
  (``--fine-layers 2``: 24 layers over face tokens, 2 over each face's codes, context 4801),
  eager only.

On one H100 the whole check is sized for under 8 minutes (bench/gpu_check.sh stops it at 8);
nothing reaches the network. The JSON file is rewritten after every section (``"partial": true``
until the end), so a run cut short keeps the sections it finished.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/ helpers, when imported from elsewhere
from common import synthetic_meshes, timed_steps  # noqa: E402  (also puts the repository on sys.path)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_reset(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def _peak_mb(device: torch.device) -> dict:
    import resource

    if device.type == "cuda":
        return {"peak_memory_mb": round(torch.cuda.max_memory_allocated(device) / 2**20), "memory_kind": "CUDA max allocated"}
    return {"peak_memory_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024), "memory_kind": "process max RSS"}


def env(device: torch.device) -> dict:
    out = {"device": str(device), "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or platform.machine(),
           "torch": torch.__version__, "python": platform.python_version(), "cuda": torch.version.cuda,
           "cudnn": torch.backends.cudnn.version() if torch.backends.cudnn.is_available() else None,
           "threads": torch.get_num_threads()}
    try:
        import triton

        out["triton"] = triton.__version__
    except ImportError:
        out["triton"] = None
    if device.type == "cuda":
        out["bf16_supported"] = torch.cuda.is_bf16_supported()
        out["gpu_memory_gb"] = round(torch.cuda.get_device_properties(device).total_memory / 2**30, 1)
    return out


def _train_steps(model, loss_fn, device, precision, steps, lr=1e-4):
    """``steps`` AdamW steps (the first untimed) -> (seconds per timed step list, last loss)."""
    from meshgpt_model.train.config import TrainConfig
    from meshgpt_model.train.device import autocast
    from meshgpt_model.train.optim import build_optimizer

    opt = build_optimizer(model, TrainConfig(lr=lr), device)
    _, times, loss = timed_steps(model, loss_fn, opt, device, steps, warmup=1, autocast=autocast(device, precision))
    return times, loss


def autoencoder(device: torch.device, quick: bool) -> dict:
    from meshgpt_model.nn.autoencoder import AutoencoderConfig, MeshAutoencoder
    from meshgpt_model.train.data import collate_meshes
    from meshgpt_model.train.device import enable_tf32

    preset = "tiny" if quick else "paper"
    batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in collate_meshes(synthetic_meshes(8, small=quick)).items()}
    faces = int(batch["face_mask"].sum())
    steps = 3 if quick else 20
    enable_tf32(device)
    out = {"preset": preset, "meshes_per_step": int(batch["face_mask"].shape[0]), "faces_per_step": faces, "steps": steps}
    for precision in ("bf16", "fp32"):
        torch.manual_seed(0)
        model = MeshAutoencoder(AutoencoderConfig.preset(preset)).to(device).train()
        _peak_reset(device)
        times, loss = _train_steps(model, lambda m: m(batch)["loss"], device, precision, steps)
        step = float(np.median(times))
        out[precision] = {"loss_after_steps": loss, "steps_per_s": round(1 / step, 3),
                          "faces_per_s": round(faces / step), **_peak_mb(device)}
        del model
    out["loss_relative_difference"] = abs(out["bf16"]["loss_after_steps"] / out["fp32"]["loss_after_steps"] - 1)
    return out


def gpt(device: torch.device, quick: bool, budget_s: float, compile: bool = True, fine_layers: int = 0) -> dict:
    """Training steps of the paper GPT (``fine_layers`` > 0: the hierarchical GPT on the same
    sizes, its trunk over faces), as ``train gpt`` runs them (``logits=False``)."""
    from meshgpt_model.nn.gpt import GPT, GPTConfig
    from meshgpt_model.train.device import compile_unavailable, enable_tf32, peak_flops, resolve_precision

    preset = "tiny" if quick else "paper"
    config = GPTConfig.preset(preset).with_fine_layers(fine_layers)
    precision = resolve_precision("auto", device)
    enable_tf32(device)
    batch = 2 if quick else 8
    t = config.context_length if not quick else 256
    steps = 2 if quick else 10
    out = {"preset": preset, "fine_layers": fine_layers, "precision": precision, "batch": batch, "tokens_per_sequence": t}
    peak = peak_flops(device, precision)
    for compiled in (False, True):
        key = "compiled" if compiled else "eager"
        if compiled:
            reason = compile_unavailable(device) or (None if compile else "--skip-compile")
            if reason:
                out[key] = {"skipped": reason}
                continue
        start = time.perf_counter()
        torch.manual_seed(0)
        model = GPT(config, code_embeddings=torch.randn(config.vocab_size - 1, config.code_dim)).to(device).train()
        n_params = sum(p.numel() for p in model.parameters() if p.requires_grad)
        flops_per_token = model.flops_per_token()
        tokens = torch.randint(0, config.vocab_size - 1, (batch, t), device=device)
        if compiled:
            model.compile()
        _peak_reset(device)
        b = batch
        while True:
            try:
                times, loss = _train_steps(model, lambda m: m(tokens[:b], tokens[:b], logits=False)[1], device, precision, steps)
                break
            except torch.OutOfMemoryError:
                if b == 1:
                    raise
                b //= 2
                _peak_reset(device)
        step = float(np.median(times))
        rate = b * t / step
        out[key] = {"batch": b, "tokens_per_s": round(rate), "seconds_per_step": round(step, 4),
                    "first_step_s_incl_compile": round(time.perf_counter() - start - sum(times), 1),
                    "loss": loss, "mfu": round(flops_per_token * rate / peak, 4) if peak else None, **_peak_mb(device)}
        out["parameters"] = n_params
        out["flops_per_token"] = flops_per_token
        del model
        if time.perf_counter() - start > budget_s:
            out["note"] = "stopped early: over the section's time budget"
            break
    if not peak:
        out["mfu_note"] = "no peak FLOP/s known for this device (CPU or unlisted GPU): MFU left empty"
    return out


def syncs(device: torch.device, quick: bool, work: Path) -> dict:
    """Host-device waits per optimizer step of the Trainer (what ``train autoencoder`` and
    ``train gpt`` run), counted with torch.profiler (meshgpt_model.train.syncs): the project's,
    the quantizer library's, beside the tokens/s of the ``gpt`` section. The paper presets
    (``--quick``: tiny) at a micro-batch of 2 small meshes, 2 against 4 steps."""
    from meshgpt_model.nn.autoencoder import AutoencoderConfig, MeshAutoencoder
    from meshgpt_model.nn.gpt import GPTConfig
    from meshgpt_model.train.gpt_run import MeshGPTRun
    from meshgpt_model.train.config import train_config
    from meshgpt_model.train.syncs import trainer_syncs

    preset = "tiny" if quick else "paper"
    items = synthetic_meshes(8, small=True)
    out = {"preset": preset}
    ae_config = AutoencoderConfig.preset(preset)
    for model in ("autoencoder", "gpt"):
        config = train_config(model, preset, device=str(device), batch_size=2, grad_accum=1, warmup_steps=0,
                              checkpoint_every=10_000)
        if model == "autoencoder":
            def make():
                return MeshAutoencoder(ae_config)
        else:
            gpt_config = GPTConfig.preset(preset).with_autoencoder(ae_config)

            def make():  # a trained autoencoder's codebook is initialised: so is this one
                ae = MeshAutoencoder(ae_config)
                ae.quantizer.initialise(torch.randn(ae_config.codebook_size, ae_config.code_dim))
                return MeshGPTRun(ae, gpt_config)
        out[model] = trainer_syncs(make, {"name": model}, items, config, 2, work / f"syncs_{model}")
    return out


def sampling(device: torch.device, quick: bool) -> dict:
    """Loaded from a checkpoint as ``sample`` loads it: fp32 weights under the precision's autocast
    (``batch_1``, ``batch_32``), then bf16 weights (``GPT.load(dtype=bf16)``, what ``sample``
    does under bf16, the CUDA default: ``bf16_weights``)."""
    from meshgpt_model.nn.gpt import GPT, GPTConfig
    from meshgpt_model.train.device import autocast, resolve_precision

    preset = "tiny" if quick else "paper"
    config = GPTConfig.preset(preset)
    precision = resolve_precision("auto", device)
    torch.manual_seed(0)
    new = 24 if quick else 600
    out = {"preset": preset, "precision": precision, "new_tokens": new}
    with tempfile.TemporaryDirectory() as tmp:
        GPT(config, code_embeddings=torch.randn(config.vocab_size - 1, config.code_dim)).save(tmp)
        for weights in ("fp32", "bf16"):
            model = GPT.load(tmp, device, dtype=torch.bfloat16 if weights == "bf16" else None)
            rows = {"weights_mb": round(sum(t.numel() * t.element_size() for t in model.state_dict().values()) / 2**20, 1)}
            for b in (1, 32):
                g = torch.Generator(device=device).manual_seed(0)
                _peak_reset(device)
                _sync(device)
                t = time.perf_counter()
                with torch.no_grad(), autocast(device, precision if weights == "fp32" else "fp32"):
                    seqs = model.generate(b, new, temperature=1.0, generator=g)
                _sync(device)
                seconds = time.perf_counter() - t
                total = sum(len(q) for q in seqs)
                rows[f"batch_{b}"] = {"tokens": total, "seconds": round(seconds, 3), "tokens_per_s": round(total / seconds, 1),
                                      **_peak_mb(device)}
            del model
            if weights == "fp32":
                out.update(rows)
            else:
                out["bf16_weights"] = rows
    return out


def chamfer(device: torch.device, quick: bool) -> dict:
    from meshgpt_model.evaluate.shape_metrics import chamfer_matrix, metrics_from_distances

    n, points = (8, 256) if quick else (200, 1024)
    rng = np.random.default_rng(0)
    gen = rng.normal(size=(n, points, 3)).astype(np.float32) * rng.uniform(0.5, 1.5, (n, 1, 3)).astype(np.float32)
    ref = rng.normal(size=(n, points, 3)).astype(np.float32) * rng.uniform(0.5, 1.5, (n, 1, 3)).astype(np.float32)
    out = {"shapes": [n, n], "points": points}
    results = {}
    for dev in dict.fromkeys([str(device), "cpu"]):
        t = time.perf_counter()
        d = [chamfer_matrix(gen, ref, dev, progress=False), chamfer_matrix(gen, None, dev, progress=False),
             chamfer_matrix(ref, None, dev, progress=False)]
        results[dev] = d
        out[f"seconds_{'cpu' if dev == 'cpu' else 'device'}"] = round(time.perf_counter() - t, 2)
        out[f"metrics_{'cpu' if dev == 'cpu' else 'device'}"] = metrics_from_distances(*d)
    if str(device) != "cpu":
        diff = max(float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-12))) for a, b in zip(results[str(device)], results["cpu"]))
        out["max_relative_difference"] = diff
        out["within_float32"] = diff < 1e-4
        out["metrics_equal"] = out["metrics_device"] == out["metrics_cpu"]
    return out


DDP_SCRIPT = r"""
import os, sys, time, json, torch, torch.distributed as td
from torch.nn.parallel import DistributedDataParallel
t0 = time.perf_counter()
dev = torch.device(sys.argv[1])
td.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
if dev.type == "cuda":
    torch.cuda.set_device(dev)
init = time.perf_counter() - t0
model = DistributedDataParallel(torch.nn.Linear(64, 64).to(dev), device_ids=[dev.index or 0] if dev.type == "cuda" else None)
loss = model(torch.randn(8, 64, device=dev)).square().mean()
loss.backward()
flag = torch.ones(1, device=dev)
td.all_reduce(flag)
if dev.type == "cuda":
    torch.cuda.synchronize()
print(json.dumps({"backend": td.get_backend(), "world_size": td.get_world_size(), "init_s": round(init, 3),
                  "step_s": round(time.perf_counter() - t0 - init, 3), "all_reduce": float(flag.item()),
                  "grad_finite": bool(torch.isfinite(model.module.weight.grad).all())}))
td.destroy_process_group()
"""


def ddp(device: torch.device) -> dict:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env_vars = {**os.environ, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "WORLD_SIZE": "1", "RANK": "0",
                "LOCAL_RANK": "0"}
    dev = "cuda:0" if device.type == "cuda" else "cpu"
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", DDP_SCRIPT, dev], env=env_vars, capture_output=True, text=True, timeout=180)
    if r.returncode != 0:
        return {"error": r.stderr.strip().splitlines()[-1] if r.stderr.strip() else f"exit {r.returncode}"}
    return {**json.loads(r.stdout.strip().splitlines()[-1]), "process_s": round(time.perf_counter() - t, 2)}


def resume(device: torch.device, work: Path) -> dict:
    """The Trainer's checkpoint round trip on the device: 2 steps straight vs 1 + resume + 1."""
    from safetensors.torch import load_file

    from meshgpt_model.nn.autoencoder import AutoencoderConfig, MeshAutoencoder
    from meshgpt_model.train.data import collate_meshes
    from meshgpt_model.train.config import train_config
    from meshgpt_model.train.loop import Trainer

    items = synthetic_meshes(6, seed=1, small=True)
    config = AutoencoderConfig.preset("tiny")
    meta = {"config": config.to_dict()}

    def run(out, steps, resume):
        cfg = train_config("autoencoder", "tiny", device=str(device), batch_size=2, max_steps=steps, log_every=1)
        torch.manual_seed(0)
        trainer = Trainer(MeshAutoencoder(config), meta, items, collate_meshes, out, cfg, progress=False)
        if resume:
            assert trainer.resume(), "no checkpoint to resume"
        trainer.train()
        return load_file(str(Path(out) / "checkpoint" / "model.safetensors"))

    a = run(work / "straight", 2, False)
    run(work / "split", 1, False)
    b = run(work / "split", 2, True)
    diff = max(float((a[k].double() - b[k].double()).abs().max()) if a[k].numel() else 0.0 for k in a)
    return {"steps": 2, "tensors": len(a), "max_abs_weight_difference": diff, "bitwise_equal": diff == 0.0,
            "same_keys": sorted(a) == sorted(b)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="Tiny presets and a few steps (runs on a CPU in about a minute).")
    parser.add_argument("--device", default="auto", help="auto (CUDA when available), cpu or cuda[:N].")
    parser.add_argument("--out", type=Path, default=None, help="Also write the JSON here (default: $OUT/gpu_check.json when $OUT is set).")
    parser.add_argument("--skip-compile", action="store_true", help="Leave out the compiled GPT (compiling takes about a minute on 2 CPU cores).")
    parser.add_argument("--only", default="", help="Comma-separated sections to run (default: all).")
    args = parser.parse_args()
    from meshgpt_model.train.device import resolve_device

    device = resolve_device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(max(1, min(torch.get_num_threads(), 4)))
    report = {"check": "gpu_check", "quick": args.quick, "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    t0 = time.perf_counter()
    target = args.out or (Path(os.environ["OUT"]) / "gpu_check.json" if os.environ.get("OUT") else None)

    def write(report: dict) -> None:  # after every section: a run cut short keeps what it measured
        if target is not None:
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(json.dumps(report, default=float) + "\n")

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        sections = {
            "env": lambda: env(device),
            "autoencoder": lambda: autoencoder(device, args.quick),
            "gpt": lambda: gpt(device, args.quick, budget_s=240, compile=not args.skip_compile),
            "syncs": lambda: syncs(device, args.quick, work),
            "sampling": lambda: sampling(device, args.quick),
            "chamfer": lambda: chamfer(device, args.quick),
            "ddp": lambda: ddp(device),
            "resume": lambda: resume(device, work),
            # last: a run cut short keeps the paper model's sections
            "gpt_hierarchical": lambda: gpt(device, args.quick, budget_s=60, compile=False, fine_layers=2),
        }
        only = [s for s in args.only.split(",") if s]
        unknown = sorted(set(only) - set(sections))
        if unknown:
            parser.error(f"unknown sections {unknown}; choose from {list(sections)}")
        for name, run in sections.items():
            if only and name not in only:
                continue
            t = time.perf_counter()
            try:
                report[name] = run()
            except Exception as e:  # one failing section must not lose the others' figures
                report[name] = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=3)[-1500:]}
            report[name]["section_s"] = round(time.perf_counter() - t, 1)
            print(f"gpu_check: {name} done in {report[name]['section_s']} s", file=sys.stderr, flush=True)
            write({**report, "partial": True})
    report["total_s"] = round(time.perf_counter() - t0, 1)
    report["errors"] = sorted(k for k, v in report.items() if isinstance(v, dict) and "error" in v)
    text = json.dumps(report, default=float)
    print(text, flush=True)
    write(report)


if __name__ == "__main__":
    main()
