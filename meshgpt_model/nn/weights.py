"""Loading a ``model.safetensors`` file with one copy of the weights in memory, optionally cast.

safetensors' ``load_model`` copies the file into a model that already holds (randomly
initialised) weights, so loading peaks at twice the model; and its ``safe_open`` maps the file,
so a model cast while it is read (bf16 weights for sampling) would still touch, and keep
resident, every fp32 page of the mapping. :func:`load_state` fills a model whose parameters were
built on the ``meta`` device (no storage): each tensor is read with a plain file read into its
own buffer (:func:`read_tensors`, the file format as safetensors documents it: an 8-byte
little-endian header length, a JSON header of dtype, shape and byte offsets, then the data), or
read in chunks straight into its new dtype, and assigned in place of the meta one. The peak is
the loaded model plus one fp32 tensor (one chunk of it when cast).
The tests check what it reads against safetensors' own reader.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import torch
from torch import nn

#: safetensors' dtype names -> torch dtypes (the ones torch has).
DTYPES = {
    "F64": torch.float64, "F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16,
    "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8, "U8": torch.uint8,
    "BOOL": torch.bool,
}


#: Bytes read at a time while a tensor is cast as it is read (the peak above the loaded model).
CHUNK_BYTES = 4 << 20


def read_tensors(path: str | Path, cast=None) -> Iterator[tuple[str, torch.Tensor]]:
    """``(name, tensor)`` for every tensor of the safetensors file ``path``, in file order, each
    read into a fresh CPU tensor (no mapping of the file). ``cast(name, dtype)`` returns the
    dtype to give that tensor (None: keep the file's); a cast tensor is read in chunks of
    :data:`CHUNK_BYTES` straight into its new dtype, so the file's copy is never held whole.
    A file that is not safetensors, is cut short or names a dtype torch lacks raises
    ``ValueError`` naming the file."""
    path = Path(path)
    with open(path, "rb") as f:
        size = f.seek(0, 2)
        f.seek(0)
        head = f.read(8)
        n = int.from_bytes(head, "little") if len(head) == 8 else -1
        if n < 2 or 8 + n > size:
            raise ValueError(f"{path} is not a safetensors file (header length {n} in {size} bytes)")
        try:
            header = json.loads(f.read(n))
        except ValueError as e:
            raise ValueError(f"{path} is not a safetensors file (its header is not JSON: {e})") from None
        header.pop("__metadata__", None)
        base = 8 + n

        def read(name: str, buffer: torch.Tensor) -> torch.Tensor:
            if f.readinto(buffer.numpy()) != buffer.numel():
                raise ValueError(f"{path}: tensor {name} could not be read whole")
            return buffer

        scratch = None  # one chunk buffer for every cast read: no allocation churn

        for name, info in sorted(header.items(), key=lambda item: item[1]["data_offsets"][0]):
            begin, end = info["data_offsets"]
            dtype = DTYPES.get(info["dtype"])
            if dtype is None:
                raise ValueError(f"{path}: tensor {name} has dtype {info['dtype']}, which torch cannot hold")
            if base + end > size:
                raise ValueError(f"{path} is cut short: tensor {name} ends at byte {base + end} of {size}")
            f.seek(base + begin)
            target = (cast(name, dtype) if cast is not None else None) or dtype
            if target == dtype:  # read straight into the tensor's own storage
                yield name, read(name, torch.empty(end - begin, dtype=torch.uint8)).view(dtype).reshape(info["shape"])
                continue
            out = torch.empty((end - begin) // dtype.itemsize, dtype=target)
            step = max(1, CHUNK_BYTES // dtype.itemsize)
            if scratch is None:
                scratch = torch.empty(max(CHUNK_BYTES, 8), dtype=torch.uint8)  # step x itemsize fits any dtype
            for i in range(0, out.numel(), step):
                j = min(out.numel(), i + step)
                out[i:j] = read(name, scratch[: (j - i) * dtype.itemsize]).view(dtype)
            yield name, out.reshape(info["shape"])


def load_state(model: nn.Module, path: str | Path, dtype: torch.dtype | None = None,
               cast_prefix: str = "") -> nn.Module:
    """Fill ``model`` (strictly: every tensor, no other) from the safetensors file ``path``, on the CPU.

    ``model`` may hold meta tensors (built under ``torch.device("meta")``) or real ones; every
    parameter and buffer in the file replaces the module's (``load_state_dict(assign=True)``,
    which keeps each parameter's ``requires_grad``). ``dtype`` casts the floating-point tensors
    whose names start with ``cast_prefix`` (all of them by default). A tensor of the model that
    the file lacks, one the file holds and the model does not, or one left on the meta device (a
    non-persistent buffer) is an error naming it.
    """
    def cast(name: str, stored: torch.dtype) -> torch.dtype | None:
        return dtype if stored.is_floating_point and name.startswith(cast_prefix) else None

    state = dict(read_tensors(path, cast if dtype is not None else None))
    result = model.load_state_dict(state, strict=False, assign=True)
    if result.unexpected_keys:
        raise RuntimeError(f"{path} holds tensors this model does not have: {result.unexpected_keys[:5]}")
    # safetensors stores a tensor shared by several modules (a codebook shared by the quantizer's
    # levels) once: a key it left out is loaded when its tensor is one that was assigned
    current = model.state_dict(keep_vars=True)
    assigned = {id(current[k]) for k in state}
    missing = [k for k in result.missing_keys if id(current[k]) not in assigned]
    if missing:
        raise RuntimeError(f"{path} lacks {len(missing)} of this model's tensors: {missing[:5]}")
    left = [n for n, t in [*model.named_parameters(), *model.named_buffers()] if t.is_meta]
    if left:
        raise RuntimeError(f"{path} left {len(left)} tensor(s) unloaded on the meta device: {left[:5]}")
    return model
