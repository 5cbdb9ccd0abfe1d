"""The output layer's cross-entropy in chunks, for vocabularies whose logits would not fit at once."""

from __future__ import annotations

import torch
import torch.nn.functional as F


class LinearCrossEntropy(torch.autograd.Function):
    """``sum_i CE(hidden_i @ weight^T, targets_i)`` in chunks of ``rows`` rows, the gradients
    computed in the forward pass: the ``(N, V)`` logits, their fp32 copy and log-softmax (1.9
    GB for 2 x 800 faces at the paper's 16,385 codes) are never all alive, and nothing is
    recomputed (the matmuls are those of an unchunked forward and backward). The idea of
    Liger-Kernel's fused linear cross-entropy, in plain torch for the CPU and any GPU."""

    @staticmethod
    def forward(ctx, hidden, weight, targets, rows):
        total = torch.zeros((), dtype=torch.float32, device=hidden.device)
        grad_hidden = torch.empty_like(hidden)
        grad_weight = torch.zeros(weight.shape, dtype=torch.float32, device=weight.device)
        for start in range(0, len(hidden), rows):
            h, y = hidden[start : start + rows], targets[start : start + rows]
            logits = (h @ weight.t()).float()  # (r, V)
            picked = logits.gather(1, y[:, None])  # (r, 1)
            top = logits.amax(-1, keepdim=True)  # (r, 1)
            g = logits.sub_(top).exp_()  # in place from here: exp(logit - max)
            norm = g.sum(-1, keepdim=True)  # (r, 1)
            total = total + (norm.log() + top - picked).sum()  # logsumexp - the target's logit
            g.div_(norm)  # softmax
            g[torch.arange(len(y), device=y.device), y] -= 1.0  # d loss / d logits
            g = g.to(h.dtype)
            grad_hidden[start : start + rows] = (g @ weight.to(h.dtype)).to(hidden.dtype)
            grad_weight += (g.t() @ h).float()
        ctx.save_for_backward(grad_hidden, grad_weight.to(weight.dtype))
        return total

    @staticmethod
    def backward(ctx, grad_total):
        grad_hidden, grad_weight = ctx.saved_tensors
        return grad_hidden * grad_total.to(grad_hidden.dtype), grad_weight * grad_total.to(grad_weight.dtype), None, None


@torch.compiler.disable
def linear_cross_entropy(hidden: torch.Tensor, weight: torch.Tensor, targets: torch.Tensor, rows: int) -> torch.Tensor:
    """Summed ``CE(hidden @ weight^T, targets)``: :class:`LinearCrossEntropy` where a gradient is
    wanted, plain chunks of ``rows`` rows otherwise (evaluation)."""
    if torch.is_grad_enabled() and (hidden.requires_grad or weight.requires_grad):
        return LinearCrossEntropy.apply(hidden, weight, targets, rows)
    total = torch.zeros((), dtype=torch.float32, device=hidden.device)
    for start in range(0, len(hidden), rows):
        logits = (hidden[start : start + rows] @ weight.t()).float()
        total = total + F.cross_entropy(logits, targets[start : start + rows], reduction="sum")
    return total
