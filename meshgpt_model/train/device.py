"""Where and how a run computes: the device, the precision (bf16 autocast), TF32, torch.compile,
the peak FLOP/s for MFU, and the process group under ``torchrun``."""

from __future__ import annotations

import functools
import os
from contextlib import nullcontext
from dataclasses import dataclass

import torch
from torch import nn

from .config import PRECISIONS


@functools.lru_cache(maxsize=1)
def cpu_has_fast_bf16() -> bool:
    """Whether this CPU multiplies bf16 in hardware (the ``avx512_bf16`` or ``amx_bf16`` flag of
    /proc/cpuinfo; False where that file is missing): there bf16 autocast is faster than fp32
    (docs/micro_benchmark.md), without those instructions it is emulated and slower."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return bool(flags & {"avx512_bf16", "amx_bf16"})
    except OSError:
        pass
    return False


def resolve_precision(precision: str, device: torch.device, training: bool = True) -> str:
    """``"bf16"`` or ``"fp32"`` for ``--precision``. ``auto``: bf16 on CUDA; for training and
    evaluation also on a CPU with bf16 instructions (:func:`cpu_has_fast_bf16`), where autocast
    is faster and trains as well (parameters, optimizer state, batch norms, the quantizer and
    the losses stay fp32, see :func:`autocast`); fp32 elsewhere. ``training`` False (sampling,
    which would load the GPT's weights themselves as bf16): bf16 on CUDA only."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, not {precision!r}")
    if precision == "auto":
        if device.type == "cuda":
            return "bf16"
        return "bf16" if training and device.type == "cpu" and cpu_has_fast_bf16() else "fp32"
    return precision


def autocast(device: torch.device, precision: str):
    """The context models run in: ``torch.autocast(device, bfloat16)`` for bf16, else nothing.

    Under it matmuls, convolutions and attention run in bf16 and their outputs are bf16; the
    parts whose statistics would suffer stay fp32 by their own ``autocast(enabled=False)``: the
    batch norms (``encoder.BatchNorm1dAnySize``, ``decoder.MaskedBatchNorm1d``: batch means and
    variances and the running averages), the vector quantizer (distances to the codebook and its
    EMA update: bf16 moves codes), the losses (log-softmax / cross-entropy in fp32), and
    ``MeshAutoencoder.encode`` as a whole (GPT tokens must not depend on the precision).
    Parameters, gradients and optimizer state stay fp32 (autocast casts copies), so no loss
    scaling is needed (bf16 has fp32's exponent range)."""
    if resolve_precision(precision, device) == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return nullcontext()


def enable_tf32(device: torch.device) -> None:
    """On CUDA let fp32 matmuls and convolutions use TF32 tensor cores (the fp32 parts of a
    bf16 run and fp32 runs; 10-bit mantissa inputs, fp32 accumulate). No effect elsewhere."""
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True


#: Dense peak FLOP/s per GPU for the MFU estimate, by a substring of the CUDA device name:
#: (bf16 tensor cores, TF32 tensor cores), from NVIDIA's datasheets (SXM parts, no sparsity).
PEAK_FLOPS = {
    "H200": (989e12, 494.5e12),
    "H100": (989e12, 494.5e12),
    "A100": (312e12, 156e12),
}


def peak_flops(device: torch.device, precision: str) -> float | None:
    """The device's dense peak FLOP/s at ``precision`` ("bf16"/"fp32": TF32), or None where
    unknown (CPUs, other GPUs): MFU is then left empty."""
    if device.type != "cuda":
        return None
    name = torch.cuda.get_device_name(device)
    for key, (bf16, tf32) in PEAK_FLOPS.items():
        if key in name:
            return bf16 if precision == "bf16" else tf32
    return None


def compile_unavailable(device: torch.device) -> str | None:
    """Why ``torch.compile`` cannot run here, or None when it can."""
    import shutil

    try:
        import torch._dynamo as dynamo
    except Exception as e:  # pragma: no cover - torch builds without dynamo
        return f"torch.compile is not available in this torch build ({e})"
    if not dynamo.is_dynamo_supported():
        return "torch.compile (dynamo) does not support this Python version"
    if device.type == "cpu" and not any(shutil.which(c) for c in (os.environ.get("CXX", "g++"), "g++", "c++", "clang++")):
        return "torch.compile on CPU needs a C++ compiler (g++ or clang++), none found on PATH"
    if device.type == "cuda":
        try:
            import triton  # noqa: F401
        except ImportError:
            return "torch.compile on CUDA needs triton, which is not installed"
    return None


def compile_model(model: nn.Module, device: torch.device, targets: list[nn.Module] | None = None) -> bool:
    """Compile ``model``'s dense parts in place (``nn.Module.compile``: state_dict keys and
    checkpoints stay the same). A model may name those parts with ``compile_targets()`` (the
    autoencoder: encoder and decoder, not the quantizer's data-dependent shapes; the GPT run:
    the GPT, not the frozen autoencoder); otherwise the whole model is compiled. A model whose
    ``compile_dynamic`` is True gets symbolic shapes from the first compile (``dynamic=True``;
    the GPT run, whose every step brings new sequence lengths); otherwise torch's automatic
    dynamic shapes. Returns False, after a one-line warning on stderr, where compile is
    unavailable. ``targets`` overrides the parts (sampling compiles
    :meth:`GPT.sampling_compile_targets`, with automatic dynamic shapes)."""
    reason = compile_unavailable(device)
    if reason is not None:
        import sys

        print(f"warning: --compile ignored: {reason}; running eagerly", file=sys.stderr)
        return False
    dynamic = None
    if targets is None:
        targets = model.compile_targets() if hasattr(model, "compile_targets") else [model]
        dynamic = True if getattr(model, "compile_dynamic", False) else None
    for part in targets:
        part.compile(dynamic=dynamic)
    return True


def resolve_device(name: str | torch.device) -> torch.device:
    """``auto`` (CUDA when available), ``cpu``, ``cuda``, ``cuda:N`` (or a ``torch.device``).

    ValueError for a string torch cannot parse; RuntimeError when CUDA is asked for and absent.
    """
    if isinstance(name, torch.device):
        dev = name
    elif name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        try:
            dev = torch.device(name)
        except RuntimeError as e:
            raise ValueError(f"unknown device {name!r}: use auto, cpu, cuda or cuda:N") from e
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"device {str(name)!r} asked for, but torch sees no CUDA device")
    return dev


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> Dist:
    """Join the process group when started by ``torchrun`` (WORLD_SIZE > 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as td

    if not td.is_initialized():
        td.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return Dist(td.get_rank(), td.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))
