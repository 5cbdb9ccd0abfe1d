"""A training checkpoint on disk: weights, optimizer state and every random-number state, in
safetensors and JSON (no pickles: loading never runs code), written atomically."""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..nn.checkpoints import CONFIG_FILE, WEIGHTS_FILE


def flatten_optimizer(state: dict) -> tuple[dict[str, torch.Tensor], dict]:
    tensors, meta = {}, {"param_groups": state["param_groups"], "state": {}}
    for pid, entries in state["state"].items():
        meta["state"][str(pid)] = {}
        for key, value in entries.items():
            if torch.is_tensor(value):
                tensors[f"{pid}.{key}"] = value.detach().cpu().contiguous()
                meta["state"][str(pid)][key] = {"tensor": f"{pid}.{key}"}
            else:
                meta["state"][str(pid)][key] = {"value": value}
    return tensors, meta


def unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state = {}
    for pid, entries in meta["state"].items():
        state[int(pid)] = {
            key: tensors[e["tensor"]] if "tensor" in e else e["value"] for key, e in entries.items()
        }
    return {"state": state, "param_groups": meta["param_groups"]}


def rng_state() -> tuple[dict[str, torch.Tensor], dict]:
    tensors = {"torch_cpu": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"torch_cuda_{i}"] = s
    py = random.getstate()
    meta = {
        "numpy": _jsonable(np.random.get_state()),
        "python": [py[0], list(py[1]), py[2]],
    }
    return tensors, meta


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return {"ndarray": x.tolist(), "dtype": str(x.dtype)}
    if isinstance(x, (tuple, list)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


def set_rng_state(tensors: dict[str, torch.Tensor], meta: dict) -> None:
    torch.set_rng_state(tensors["torch_cpu"])
    if torch.cuda.is_available():
        states = [tensors[k] for k in sorted(t for t in tensors if t.startswith("torch_cuda_"))]
        if states:
            torch.cuda.set_rng_state_all(states)
    name, keys, pos, has_gauss, cached = meta["numpy"]
    np.random.set_state((name, np.array(keys["ndarray"], dtype=keys["dtype"]), pos, has_gauss, cached))
    version, internal, gauss = meta["python"]
    random.setstate((version, tuple(internal), gauss))


def rng_prefix(rank: int) -> str:
    return "rng" if rank == 0 else f"rng{rank}"


def save_checkpoint(directory: Path, model: nn.Module, model_config: dict, optimizer, scheduler, state: dict,
                    rng_states: list[tuple[dict, dict]] | None = None) -> None:
    """Write a checkpoint directory atomically (temp dir, then rename over the old one).
    ``rng_states``: every training process's random-number states, by rank (default: this
    process's alone); rank 0's are stored as ``rng.*``, rank r's as ``rng{r}.*``."""
    from safetensors.torch import save_file, save_model

    directory = Path(directory)
    tmp = directory.with_name(directory.name + ".tmp")
    tmp.mkdir(parents=True, exist_ok=True)
    save_model(model, str(tmp / WEIGHTS_FILE))  # handles shared tensors (one codebook)
    (tmp / CONFIG_FILE).write_text(json.dumps(model_config, indent=1))
    opt_tensors, opt_meta = flatten_optimizer(optimizer.state_dict())
    rng_states = rng_states or [rng_state()]
    rng = {f"{rng_prefix(r)}.{k}": v for r, (tensors, _) in enumerate(rng_states) for k, v in tensors.items()}
    save_file({**{f"opt.{k}": v for k, v in opt_tensors.items()}, **rng}, str(tmp / "optimizer.safetensors"))
    trainer = {**state, "optimizer": opt_meta, "scheduler": scheduler.state_dict(), "rng": rng_states[0][1]}
    if len(rng_states) > 1:
        trainer["rng_ranks"] = [meta for _, meta in rng_states]
    (tmp / "trainer.json").write_text(json.dumps(trainer, indent=1))
    old = directory.with_name(directory.name + ".old")
    if directory.exists():
        directory.rename(old)
    tmp.rename(directory)
    if old.exists():
        import shutil

        shutil.rmtree(old)


def load_weights(directory: Path, model: nn.Module) -> None:
    from safetensors.torch import load_model

    load_model(model, str(Path(directory) / WEIGHTS_FILE), strict=True)
