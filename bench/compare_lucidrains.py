"""Speed and memory of our models against lucidrains' meshgpt-pytorch at matched sizes, each
configuration in a fresh process: the autoencoder (``prepare``/``run``/``matrix``) and the GPT
(``gpt-run``/``gpt-matrix``).

    # autoencoder. 1. in this project's environment: write the batch (the sample tree's first N meshes)
    python bench/compare_lucidrains.py prepare --out /tmp/ae_batch.npz [--meshes 8]
    # 2. the matrix, "ours" and "lucidrains" each in a fresh process of the interpreter given
    #    (default: this one, which then needs both packages; this repository goes on PYTHONPATH):
    python bench/compare_lucidrains.py matrix --batch /tmp/ae_batch.npz [--theirs-python PEER/bin/python]
    # GPT: our GPT against meshgpt-pytorch's MeshTransformer at its default size, random codes
    python bench/compare_lucidrains.py gpt-matrix --theirs-python PEER/bin/python [--repeats 2] \
        [--activation-checkpointing]   # ours also trains with it: rows and summaries of their own

Autoencoder, matched sizes: lucidrains' encoder (SAGEConv widths 64-128-256-256-576 for "paper"),
residual VQ (use_residual_lfq=False: the paper's RVQ, depth 2, codebook 16384 x 192) and a ResNet
decoder with the same per-block widths as ours; its attention layers off (the paper has none).
Its face graph is derived by its own code from the faces (its default use), ours comes with the
data.

GPT, matched sizes ("matched"): lucidrains' MeshTransformer with its defaults (dim 512; a coarse
decoder of 12 layers over face tokens and a fine one of 2 layers over each face's 6 codes, 16
heads of 64; GLU feed-forward, 4 memory key/values, value residuals, 4 hyper-connection streams;
2 gateloop layers before each), built on a small MeshAutoencoder of its own with the paper's
codebook (16384 codes, 2 quantizers = 6 codes per face) only to construct it. Its default
max_seq_len 8192 is not a multiple of 6 and is refused with 2 quantizers, so it gets 4800 (800
faces). Its parameters are counted without the (frozen) autoencoder's. Ours ("matched"): the
paper-800 preset (codebook 16384, context 4802) at 12 layers x 768 (12 heads of 64), the size
that matches that count (about 98M each; the JSON reports both); "matched-hier": our
hierarchical GPT in the peer's layout, 12 layers over face tokens and 2 over each face's codes,
704 wide (11 heads of 64), 98.6M. Ours trains as ``train gpt`` does (``logits=False``: the output
layer only at scored positions, the fused loss in chunks of about 2^24 logits). Each trains on random codes of B meshes of
F faces (6 codes per face; ours adds START and END, theirs SOS and EOS), tokens/s counting the
B x (6F + 1) predicted tokens, AdamW, fp32; and samples one 100-face mesh (600 codes + END) with
its KV cache at temperature 1 and top-k 10 % (lucidrains' default filter; ours given the same k).
Ours samples as ``sample`` does, from a checkpoint (``gpt-save``, written by a fresh process, is
loaded with ``GPT.load``), twice: fp32 weights, and bf16 weights (``sample --precision bf16``,
the default on CUDA); the peer samples with its fp32 weights, built in its process.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

SIZES = {
    "tiny": {"encoder": (192, 192, 96), "code_dim": 32, "codebook": 4096, "decoder": (128, 128, 128, 128)},
    "paper": {
        "encoder": (64, 128, 256, 256, 576),
        "code_dim": 192,
        "codebook": 16384,
        "decoder": (512,) * 3 + (384,) * 4 + (384,) * 6 + (320,) * 3,
    },
}

#: GPT sizes: ours as (preset, n_layer, n_embd, n_head, fine_layers), theirs as MeshTransformer
#: keywords (its defaults for "matched"); both read codes of a ``codebook``-code, 2-quantizer
#: autoencoder. "matched": our flat GPT (the paper's); "matched-hier": our hierarchical GPT with
#: the peer's layout (12 layers over faces, 2 over each face's codes), 704 wide to match the count.
_TINY_THEIRS = {"max_seq_len": 1536, "dim": 128, "attn_depth": 2, "attn_heads": 4, "attn_dim_head": 32,
                "fine_attn_depth": 1, "coarse_pre_gateloop_depth": 1, "fine_pre_gateloop_depth": 1}
GPT_SIZES = {
    "matched": {"ours": ("paper-800", 12, 768, 12, 0), "codebook": 16384, "theirs": {"max_seq_len": 4800}},
    "matched-hier": {"ours": ("paper-800", 12, 704, 11, 2), "codebook": 16384, "theirs": {"max_seq_len": 4800}},
    # for the smoke tests: both small
    "tiny": {"ours": ("tiny", 2, 128, 4, 0), "codebook": 256, "theirs": _TINY_THEIRS},
    "tiny-hier": {"ours": ("tiny", 2, 128, 4, 1), "codebook": 256, "theirs": _TINY_THEIRS},
}

#: The training and sampling configurations of ``gpt-matrix``: (mode, meshes, faces).
GPT_CONFIGS = (("train", 2, 800), ("train", 8, 200), ("sample", 1, 100))


# -- shared helpers -------------------------------------------------------------------------------


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _start(threads: int) -> float:
    """Fix the threads and the seed; return the peak RSS so far (after the imports: lucidrains'
    package imports transformers too), the baseline the run's own memory is measured above."""
    import torch

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    return _rss_mb()


def _report(baseline: float, **fields) -> None:
    """Print the run's one JSON line: its fields, peak memory, versions, threads and load."""
    import torch

    print(json.dumps({
        **fields,
        "peak_rss_mb": round(_rss_mb()), "peak_rss_above_imports_mb": round(_rss_mb() - baseline),
        "torch": torch.__version__, "threads": torch.get_num_threads(),
        "loadavg": [round(x, 2) for x in os.getloadavg()],
    }))


def _median_step_seconds(step, parameters, steps: int, warmup=None) -> float:
    """Median wall time of ``steps`` AdamW steps of ``step()`` (which returns the loss), after
    one untimed first step of ``warmup()`` (default ``step``: initialisation, allocation,
    optimizer state)."""
    import torch

    opt = torch.optim.AdamW(parameters, lr=1e-4)
    times = []
    for i in range(steps + 1):
        t = time.perf_counter()
        loss = step() if i or warmup is None else warmup()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i:
            times.append(time.perf_counter() - t)
    return float(np.median(times))


def _lucidrains():
    """meshgpt_pytorch, imported. Its text conditioning imports open_clip, which needs a
    torchvision matching torch; where none is installed (PyPI has no CPU build of it), a stand-in
    ``open_clip`` module lets the package import: nothing here conditions on text."""
    try:
        import meshgpt_pytorch
    except ModuleNotFoundError as e:
        if e.name != "torchvision":
            raise
        import types

        for name in [m for m in sys.modules if m.startswith(("meshgpt_pytorch", "classifier_free_guidance_pytorch"))]:
            del sys.modules[name]
        sys.modules["open_clip"] = types.ModuleType("open_clip")
        import meshgpt_pytorch
    try:  # its quantizer logs deprecation warnings through loguru
        from loguru import logger

        logger.remove()
    except ImportError:
        pass
    return meshgpt_pytorch


def _env() -> dict:
    """This process's environment with this repository on PYTHONPATH."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}


def _fresh(python: str, args: list[str], fallback: dict, extra: dict | None = None) -> dict:
    """Run this script with ``args`` in a fresh ``python`` process (this repository on its path);
    print and return the JSON line it printed (or ``fallback`` with the error's tail), with
    ``extra``'s fields added."""
    proc = subprocess.run([python, __file__, *args], capture_output=True, text=True, env=_env())
    line = [x for x in proc.stdout.splitlines() if x.startswith("{")]
    row = {**(json.loads(line[-1]) if line else {**fallback, "error": proc.stderr[-800:]}), **(extra or {})}
    print(json.dumps(row), flush=True)
    return row


def _python_of(args, impl: str) -> str:
    return args.ours_python if impl == "ours" else args.theirs_python


# -- autoencoder ----------------------------------------------------------------------------------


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
        Lucid = _lucidrains().MeshAutoencoder
    baseline = _start(args.threads)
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
    per_step = _median_step_seconds(step, model.parameters(), args.steps)  # the first step (k-means init) untimed
    _report(
        baseline, impl=args.impl, size=args.size, parameters=sum(p.numel() for p in model.parameters()),
        faces_per_step=faces_total, seconds_per_step=round(per_step, 4), faces_per_second=round(faces_total / per_step),
    )


def matrix(args) -> None:
    for size in args.sizes.split(","):
        for impl in ("ours", "lucidrains"):
            _fresh(_python_of(args, impl),
                   ["run", "--impl", impl, "--size", size, "--batch", str(args.batch), "--steps", str(args.steps),
                    "--threads", str(args.threads)],
                   {"impl": impl, "size": size})


# -- GPT ------------------------------------------------------------------------------------------


def _ours_gpt(size: dict):
    import dataclasses

    import torch

    from meshgpt_model.nn.gpt import GPT, GPTConfig

    preset, n_layer, n_embd, n_head, fine_layers = size["ours"]
    # 6 codes per face like the peer's 2-quantizer autoencoder (our tiny preset now reads 9), and
    # the peer's context where it is set smaller than the preset's.
    base = GPTConfig.preset(preset)
    context = min(base.context_length, size["theirs"]["max_seq_len"] + 2)
    config = dataclasses.replace(base, n_layer=n_layer, n_embd=n_embd, n_head=n_head, codes_per_face=6,
                                 context_length=context, vocab_size=size["codebook"] + 1).with_fine_layers(fine_layers)
    model = GPT(config, code_embeddings=torch.randn(size["codebook"], config.code_dim))
    return model, model.num_parameters()


def _their_gpt(size: dict):
    lucid = _lucidrains()
    # its autoencoder only supplies the codebook size and quantizer count: kept small
    autoencoder = lucid.MeshAutoencoder(
        num_discrete_coors=128, encoder_dims_through_depth=(32, 64), decoder_dims_through_depth=(64, 64),
        dim_codebook=32, codebook_size=size["codebook"], num_quantizers=2, use_residual_lfq=False,
    )
    model = lucid.MeshTransformer(autoencoder, **size["theirs"])
    own = {id(p) for p in autoencoder.parameters()}
    return model, sum(p.numel() for p in model.parameters() if id(p) not in own)


def gpt_save(args) -> None:
    """Write our GPT at ``--size`` (random weights, fp32) as a checkpoint for ``gpt-run --checkpoint``."""
    model, _ = _ours_gpt(GPT_SIZES[args.size])
    model.save(args.out)


def gpt_run(args) -> None:
    import torch

    if args.impl == "ours":
        from meshgpt_model.nn.gpt import GPT
        from meshgpt_model.nn.sequences import collate_examples, training_example
    else:
        _lucidrains()
    if args.weights != "fp32" and (args.impl != "ours" or args.mode != "sample"):
        raise SystemExit("--weights bf16 is for our sampling only")
    baseline = _start(args.threads)
    size = GPT_SIZES[args.size]
    if args.checkpoint is not None:  # the user's path: ``sample`` loads a checkpoint (bf16 when asked)
        if args.impl != "ours":
            raise SystemExit("--checkpoint is ours")
        model = GPT.load(args.checkpoint, dtype=torch.bfloat16 if args.weights == "bf16" else None)
        parameters = model.num_parameters()
    else:
        model, parameters = (_ours_gpt if args.impl == "ours" else _their_gpt)(size)
    codes = torch.from_numpy(np.random.default_rng(0).integers(0, size["codebook"], (args.meshes, args.faces * 6)))
    tokens = args.meshes * (args.faces * 6 + 1)  # predicted per step: every code and the END/EOS
    row = {"impl": args.impl, "size": args.size, "mode": args.mode, "parameters": parameters,
           "meshes": args.meshes, "faces": args.faces, "weights": args.weights,
           "loaded": args.checkpoint is not None, "activation_checkpointing": args.activation_checkpointing}
    if args.activation_checkpointing and (args.impl != "ours" or args.mode != "train"):
        raise SystemExit("--activation-checkpointing is for our training only")
    if args.mode == "train":
        model.train()
        if args.impl == "ours":
            model.activation_checkpointing = args.activation_checkpointing  # as ``train gpt --activation-checkpointing``
        if args.impl == "ours":
            inputs, targets = collate_examples([training_example(c, model.config) for c in codes])

            def step(n=len(inputs), t=inputs.shape[1]):  # the training path: no logits kept
                return model(inputs[:n, :t], targets[:n, :t], logits=False)[1]
        else:
            def step(n=len(codes), t=codes.shape[1]):
                return model.forward_on_codes(codes=codes[:n, :t], return_loss=True)

        trained = [p for p in model.parameters() if p.requires_grad]  # theirs: without its frozen autoencoder
        # the untimed first step (optimizer state, one-time initialisation) on the first mesh's
        # first 50 faces: a full-size one would double the run's time at these sizes
        per_step = _median_step_seconds(step, trained, args.steps, warmup=lambda: step(1, 6 * min(50, args.faces)))
        row.update(tokens_per_step=tokens, steps=args.steps, seconds_per_step=round(per_step, 3),
                   tokens_per_second=round(tokens / per_step, 1))
    else:
        model.eval()
        wanted = args.faces * 6 + 1  # a whole mesh: its codes and END
        k = math.ceil(0.1 * (size["codebook"] + 1))  # lucidrains' default filter: top 10 % of the logits
        t = time.perf_counter()
        with torch.no_grad():
            if args.impl == "ours":
                generated = len(model.generate(1, wanted, temperature=1.0, top_k=k, use_cache=True)[0])
            else:
                out = model.generate(batch_size=1, max_seq_len=wanted, temperature=1.0, cache_kv=True, return_codes=True)
                generated = int((out != model.pad_id).sum()) + 1  # the last (END or a code past whole faces) is cut
        elapsed = time.perf_counter() - t
        row.update(tokens_generated=generated, seconds=round(elapsed, 3), tokens_per_second=round(generated / elapsed, 1),
                   seconds_per_mesh=round(elapsed * wanted / generated, 2))
    _report(baseline, **row)


def gpt_matrix(args) -> None:
    """Every configuration for both, ``--repeats`` times, interleaved (ours, theirs, ours, ...)
    so both see the same load; then one summary line per configuration."""
    import tempfile

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = Path(tmp) / "ours"
        configs = [(m, b, f) for m, b, f in GPT_CONFIGS if not args.only or f"{m}:{b}x{f}" in args.only.split(",")]
        if "ours" in args.impls.split(",") and any(m == "sample" for m, _, _ in configs):
            # ours samples as ``sample`` does, from a checkpoint (written by a fresh process)
            done = subprocess.run([args.ours_python, __file__, "gpt-save", "--size", args.size, "--out", str(checkpoint)],
                                  capture_output=True, text=True, env=_env())
            if done.returncode:
                raise SystemExit(f"gpt-save failed: {done.stderr[-800:]}")
        for repeat in range(args.repeats):
            for mode, meshes, faces in configs:
                # (impl, weights, activation checkpointing): ours samples twice, with fp32 and
                # bf16 weights (``sample --precision bf16``); with --activation-checkpointing ours
                # also trains with it
                if mode == "sample":
                    ours = [("ours", "fp32", False), ("ours", "bf16", False)]
                else:
                    ours = [("ours", "fp32", False)] + [("ours", "fp32", True)] * args.activation_checkpointing
                for impl, weights, checkpointed in ours + [("lucidrains", "fp32", False)]:
                    if impl not in args.impls.split(","):
                        continue
                    extra_args = ["--checkpoint", str(checkpoint), "--weights", weights] if impl == "ours" and mode == "sample" else []
                    extra_args += ["--activation-checkpointing"] * checkpointed
                    row = _fresh(_python_of(args, impl),
                                 ["gpt-run", "--impl", impl, "--size", args.size, "--mode", mode, "--meshes", str(meshes),
                                  "--faces", str(faces * args.faces_scale // 100 or 1), "--steps", str(args.steps),
                                  "--threads", str(args.threads), *extra_args],
                                 {"impl": impl, "size": args.size, "mode": mode, "meshes": meshes, "faces": faces, "weights": weights,
                                  "activation_checkpointing": checkpointed},
                                 {"repeat": repeat})
                    rows.append(row)
    for mode, meshes, faces in GPT_CONFIGS:
        mine = [r for r in rows if r.get("mode") == mode and r.get("meshes") == meshes and "error" not in r]
        theirs = [r for r in mine if r["impl"] == "lucidrains"]
        for weights, checkpointed, label in (("fp32", False, ""), ("bf16", False, " (ours: bf16 weights)"),
                                             ("fp32", True, " (ours: activation checkpointing)")):
            ours = [r for r in mine if r["impl"] == "ours" and r.get("weights", "fp32") == weights
                    and r.get("activation_checkpointing", False) == checkpointed]
            if ours and theirs:
                print(json.dumps({
                    "summary": f"{mode} {meshes}x{mine[0]['faces']}{label}",
                    "speed_ratios": [round(a["tokens_per_second"] / b["tokens_per_second"], 2) for a, b in zip(ours, theirs)],
                    "memory_ratios": [round(a["peak_rss_above_imports_mb"] / b["peak_rss_above_imports_mb"], 2)
                                      for a, b in zip(ours, theirs)]}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    a = sub.add_parser("prepare")
    a.add_argument("--out", type=Path, required=True)
    a.add_argument("--meshes", type=int, default=8)
    a = sub.add_parser("gpt-save")
    a.add_argument("--size", choices=list(GPT_SIZES), default="matched")
    a.add_argument("--out", type=Path, required=True)
    for name in ("run", "matrix", "gpt-run", "gpt-matrix"):
        b = sub.add_parser(name)
        b.add_argument("--threads", type=int, default=2)
        if name in ("run", "matrix"):
            b.add_argument("--batch", type=Path, required=True)
            b.add_argument("--steps", type=int, default=3)
        if name in ("run", "gpt-run"):
            b.add_argument("--impl", choices=["ours", "lucidrains"], required=True)
        else:
            b.add_argument("--ours-python", default=sys.executable, help="interpreter for ours (default: this one)")
            b.add_argument("--theirs-python", default=sys.executable, help="interpreter with meshgpt-pytorch (default: this one)")
        if name == "run":
            b.add_argument("--size", choices=list(SIZES), required=True)
        elif name == "matrix":
            b.add_argument("--sizes", default="tiny,paper")
        elif name == "gpt-run":
            b.add_argument("--size", choices=list(GPT_SIZES), default="matched")
            b.add_argument("--mode", choices=["train", "sample"], required=True)
            b.add_argument("--meshes", type=int, required=True)
            b.add_argument("--faces", type=int, required=True)
            b.add_argument("--steps", type=int, default=1, help="timed training steps after the warm-up")
            b.add_argument("--checkpoint", type=Path, help="ours: load this gpt-save checkpoint (as `sample` does)")
            b.add_argument("--activation-checkpointing", action="store_true",
                           help="ours, training: recompute each block in the backward pass (train gpt --activation-checkpointing)")
            b.add_argument("--weights", choices=["fp32", "bf16"], default="fp32",
                           help="ours, sampling: load the weights as bf16 (`sample --precision bf16`)")
        else:
            b.add_argument("--size", choices=list(GPT_SIZES), default="matched")
            b.add_argument("--repeats", type=int, default=2)
            b.add_argument("--steps", type=int, default=1, help="timed training steps after the warm-up")
            b.add_argument("--faces-scale", type=int, default=100, help="percent of each configuration's faces (for smoke runs)")
            b.add_argument("--impls", default="ours,lucidrains")
            b.add_argument("--only", default="", help="e.g. train:2x800,sample:1x100 (default: all)")
            b.add_argument("--activation-checkpointing", action="store_true",
                           help="ours also trains with activation checkpointing (its own rows and summaries)")
    args = p.parse_args()
    {"prepare": prepare, "run": run_one, "matrix": matrix, "gpt-save": gpt_save, "gpt-run": gpt_run,
     "gpt-matrix": gpt_matrix}[args.what](args)


if __name__ == "__main__":
    main()
