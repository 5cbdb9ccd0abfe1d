"""What the benchmark scripts share, imported as ``from common import ...`` (a script run as
``python bench/NAME.py`` has this folder first on ``sys.path``): a small tokenized dataset of the
sample generator's models, synthetic meshes built with numpy alone (for machines without
Blender), and the timed optimizer-step loop."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path

import numpy as np

#: The repository, for scripts that import the packages from a checkout that was not installed.
ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(1, str(ROOT))


def sample_tokenized(tmp: Path, count: int = 3, seed: int = 0) -> Path:
    """``tmp/tok``: ``count`` models per category of the sample generator, decimated and tokenized
    with every default (``tmp/src`` and ``tmp/dec`` hold the stages before)."""
    from meshgpt_data.decimate.stage import decimate_tree
    from meshgpt_data.tokenize.stage import tokenize_dataset
    from meshgpt_data.toolkit.sample import write_sample_tree

    write_sample_tree(tmp / "src", count=count, seed=seed)
    decimate_tree(tmp / "src", tmp / "dec")
    tokenize_dataset(tmp / "dec", tmp / "tok")
    return tmp / "tok"


def timed_steps(model, loss_fn: Callable, optimizer, device, steps: int, warmup: int = 1,
                autocast=None) -> tuple[list[float], list[float], float]:
    """Seconds of ``warmup + steps`` optimizer steps of ``model`` (``loss_fn(model)`` the loss, under
    ``autocast`` when given; zero_grad, backward, step), each timed alone (the device synchronized
    before and after on CUDA). Returns the warm-up steps' seconds, the timed ones' and the last
    loss."""
    import torch

    cuda = getattr(device, "type", str(device)) == "cuda"
    times, last = [], float("nan")
    for _ in range(warmup + steps):
        if cuda:
            torch.cuda.synchronize()
        t = time.perf_counter()
        with autocast if autocast is not None else nullcontext():
            loss = loss_fn(model)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
        last = float(loss.detach())
    return times[:warmup], times[warmup:], last


def synthetic_meshes(n: int, seed: int = 0, small: bool = False) -> list[dict]:
    """``n`` tori of 200-800 faces (``small``: 32-128) as dataset items (quantized, z-y-x ordered, face adjacency),
    built with numpy alone: no Blender or dataset files needed on the device machine."""
    from meshgpt_data.mesh.quantize import face_adjacency, quantize_mesh

    from meshgpt_model.train.data import mesh_item

    rng = np.random.default_rng(seed)
    items = []
    for i in range(n):
        lo, hi = (4, 9) if small else (10, 21)
        nu, nv = int(rng.integers(lo, hi)), int(rng.integers(lo, hi))  # faces = 2 nu nv <= 800
        u, v = np.meshgrid(np.arange(nu) * 2 * np.pi / nu, np.arange(nv) * 2 * np.pi / nv, indexing="ij")
        r = rng.uniform(0.15, 0.3)
        xyz = np.stack([(0.5 + r * np.cos(v)) * np.cos(u), (0.5 + r * np.cos(v)) * np.sin(u), r * np.sin(v)], -1).reshape(-1, 3)
        a = np.arange(nu * nv).reshape(nu, nv)
        b, c, d = np.roll(a, -1, 0), np.roll(a, -1, 1), np.roll(np.roll(a, -1, 0), -1, 1)
        faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
        qv, qf = quantize_mesh(xyz, faces)
        items.append(mesh_item(qv, qf, face_adjacency(qf), i))
    return items
