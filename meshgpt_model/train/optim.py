"""AdamW with the paper's parameter groups, and the learning-rate schedule (warm-up, then
constant or a cosine over steps or over the clock)."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn

from .config import TrainConfig


def lr_factor(step: int, config: TrainConfig, seconds: float | None = None, warm_end: float | None = None) -> float:
    """The learning rate after ``step`` optimizer steps, as a fraction of ``config.lr``: linear
    warm-up ``(step + 1) / warmup_steps``, then constant or a half cosine from 1 down to
    ``min_lr / lr`` at ``decay_steps`` (0: ``max_steps``), flat after that.

    A run whose length is its time limit (:attr:`TrainConfig.time_budget`) decays over the clock
    instead: ``seconds`` trained so far, ``warm_end`` the seconds at which the warm-up ended;
    progress = (seconds - warm_end) / (time_limit - warm_end), the step formula with seconds for
    steps."""
    warm = max(config.warmup_steps, 0)
    if warm and step < warm:
        return (step + 1) / warm
    if config.schedule == "constant":
        return 1.0
    if config.time_budget:
        start = warm_end or 0.0
        budget = config.time_limit * 60.0
        progress = min(max((seconds or 0.0) - start, 0.0) / max(budget - start, 1e-9), 1.0)
    else:
        end = config.decay_steps or config.max_steps
        progress = min(max(step - warm, 0) / max(end - warm, 1), 1.0)
    floor = config.min_lr / config.lr
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def no_weight_decay(module: nn.Module, name: str, parameter: nn.Parameter) -> bool:
    """Biases, every parameter of a norm layer or an embedding table, and vectors (START/END
    embeddings): weight decay would pull them to zero for no regularising benefit."""
    norms = (nn.modules.batchnorm._BatchNorm, nn.LayerNorm, nn.GroupNorm, nn.modules.instancenorm._InstanceNorm)
    return isinstance(module, (*norms, nn.Embedding)) or name.endswith("bias") or parameter.ndim < 2


def parameter_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW parameter groups: trainable weight matrices with ``weight_decay``, everything
    :func:`no_weight_decay` names without. A parameter shared by two modules is listed once."""
    decay, plain, seen = [], [], set()
    for module in model.modules():
        for name, p in module.named_parameters(recurse=False):
            if not p.requires_grad or id(p) in seen:
                continue
            seen.add(id(p))
            (plain if no_weight_decay(module, name, p) else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": plain, "weight_decay": 0.0}]


def build_optimizer(model: nn.Module, config: TrainConfig, device: torch.device | None = None) -> torch.optim.AdamW:
    """AdamW over :func:`parameter_groups`; on CUDA the fused kernel (one launch for all
    parameters instead of a loop of small ones; same update rule)."""
    fused = {"fused": True} if device is not None and device.type == "cuda" else {}
    return torch.optim.AdamW(
        parameter_groups(model, config.weight_decay), lr=config.lr, betas=tuple(config.betas), amsgrad=config.amsgrad,
        **fused,
    )


def build_scheduler(optimizer: torch.optim.Optimizer, config: TrainConfig,
                    clock: Callable[[], tuple[float, float | None]] | None = None) -> torch.optim.lr_scheduler.LambdaLR:
    """LambdaLR over :func:`lr_factor`; ``clock()`` gives ``(seconds trained, warm-up end)`` for a
    run whose length is its time limit."""
    if clock is None:
        return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, config))
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, config, *clock()))
