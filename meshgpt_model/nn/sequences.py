"""The sequences MeshGPT's transformer reads and predicts, and the training examples made of them.

Token ids
---------
``V = vocab_size``. Output classes ``0..V-2`` are values (codebook indices, or coordinate bins
``0..levels-1``), ``V-1`` is END (:attr:`~meshgpt_model.nn.gpt.GPTConfig.end_token`). The input
side has one more id, ``V`` = START (:attr:`~meshgpt_model.nn.gpt.GPTConfig.start_token`), which
is never predicted. ``-1`` (:data:`IGNORE`) means padding: as a target it is ignored by the loss,
as an input it is read as END.

The sequence
------------
A mesh of N faces with ``D`` tokens per face (D = 6 codes, or 9 coordinates: v0 xyz, v1 xyz,
v2 xyz) is the flat sequence ``s = (s_0 .. s_{DN-1})``, face-major as the dataset orders faces.
Its training example has ``L = DN + 1`` positions (:func:`training_example`)::

    position p   :  0       1      ...   DN-1        DN
    input  [p]   :  START   s_0    ...   s_{DN-2}    s_{DN-1}
    target [p]   :  s_0     s_1    ...   s_{DN-1}    END

so ``T`` counts the START position. The positional encodings of position ``p`` describe the token
that position *predicts*: face index ``p // D`` and slot ``p % D`` (START predicts face 0 slot 0;
END is predicted at face N, slot 0, so the face table has ``max_faces + 1`` rows). Positions are
absolute: a training window that starts at position ``a`` is passed with ``start_position=a``
(:func:`training_windows`). The END *input* embedding is what a position after the end reads
(padding); it is never trained by a real target, it exists because the paper suffixes the
sequence with it, and it always takes part in the graph so DDP sees a gradient for it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from .gpt import GPTConfig

#: Target id ignored by the loss (and input id read as END).
IGNORE = -1


def training_example(sequence: torch.Tensor | Sequence[int], config: GPTConfig,
                     check: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Inputs and targets of one mesh (see the module docstring for the layout).

    Args:
        sequence: the mesh's tokens, ``(N, D)`` or flat ``(D N,)`` int, face-major: its codes
            from :meth:`MeshAutoencoder.encode` (real faces only), or for coordinates
            ``vertices[faces].reshape(-1)``.
        check: refuse tokens outside the vocabulary (reads two values: on a GPU a wait for
            the device; training, whose tokens are the frozen autoencoder's or the dataset's
            own bins, passes False).

    Shapes: -> inputs ``(D N + 1,)`` int64 ``[START, s_0 .. s_{DN-1}]``, targets ``(D N + 1,)``
    int64 ``[s_0 .. s_{DN-1}, END]``.
    """
    s = torch.as_tensor(sequence, dtype=torch.long).reshape(-1)
    if s.numel() % config.tokens_per_face:
        raise ValueError(f"{s.numel()} tokens are not whole faces of {config.tokens_per_face}")
    if check and s.numel() and (int(s.min()) < 0 or int(s.max()) >= config.num_values):
        raise ValueError(f"tokens must lie in 0..{config.num_values - 1}")
    # filled on the sequence's device (a tensor made from a list would be copied from the host)
    inputs = torch.cat([torch.full((1,), config.start_token, dtype=s.dtype, device=s.device), s])
    targets = torch.cat([s, torch.full((1,), config.end_token, dtype=s.dtype, device=s.device)])
    return inputs, targets


def training_windows(sequence_length: int, context: int, stride: int) -> list[tuple[int, int]]:
    """Cut a training example of ``sequence_length`` positions into windows that fit the context.

    Window ``(start, stop)`` is ``inputs[start:stop], targets[start:stop]`` passed to
    :meth:`GPT.forward` with ``start_position=start``, so the face and slot encodings stay those
    of the whole mesh. Windows start every ``stride`` positions and the last one ends at the
    sequence's end, so every target is in at least one window; consecutive windows overlap by
    ``context - stride`` positions (the last pair by more), the only context a later window's
    first targets are predicted from. Pick one window per mesh and epoch at random, or mask
    ``targets[start:previous_stop]`` to -1 to count every target once. Only the first window holds START. A stride that is a multiple of D starts every window
    at a face boundary. A sequence that fits is one window ``(0, sequence_length)``.

    Returns ``[(start, stop), ...]`` with ``stop - start = min(context, sequence_length)``.
    """
    if context < 1 or stride < 1:
        raise ValueError("context and stride must be positive")
    if stride > context:
        raise ValueError(f"stride {stride} > context {context} would skip targets")
    if sequence_length <= context:
        return [(0, sequence_length)]
    last = sequence_length - context
    starts = list(range(0, last, stride)) + [last]
    return [(a, a + context) for a in starts]


def collate_examples(examples: Sequence[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor]:
    """Right-pad ``(inputs, targets)`` pairs to one batch: inputs with END, targets with -1.

    Causal attention keeps the padding out of every real position's logits. The batch is built
    on the examples' device (no copy through the host).

    Shapes: -> inputs ``(B, T)``, targets ``(B, T)`` int64, ``T`` the longest example.
    """
    t = max(len(i) for i, _ in examples)
    device = examples[0][0].device if torch.is_tensor(examples[0][0]) else None  # where the examples are
    inputs = torch.full((len(examples), t), IGNORE, dtype=torch.long, device=device)
    targets = torch.full((len(examples), t), IGNORE, dtype=torch.long, device=device)
    for b, (i, o) in enumerate(examples):
        inputs[b, : len(i)], targets[b, : len(o)] = i, o
    return inputs, targets


def length_groups(lengths: Sequence[int], overhead: int) -> list[list[int]]:
    """Split a batch's examples into groups of similar length, each to run padded to its own
    longest (fewer padded positions and less quadratic attention than one batch padded to the
    longest of all). Indices into ``lengths``, longest first, so the groups and their order are a
    function of the lengths alone (deterministic, resumable).

    The split minimises sum_g n_g T_g (T_g + overhead), ``n_g`` examples of longest ``T_g``
    (attention grows with T^2, the rest of the model with T; ``overhead`` in positions, the
    relative weight of the linear part), plus ``overhead^2`` per group for the cost of one more
    call; exact, by dynamic programming over the sorted lengths.
    """
    order = sorted(range(len(lengths)), key=lambda i: (-lengths[i], i))
    n = len(order)
    best = [0.0] + [float("inf")] * n  # best[k]: cost of grouping order[:k]
    cut = [0] * (n + 1)
    for k in range(1, n + 1):
        for j in range(k):  # the last group is order[j:k], longest order[j]
            t = lengths[order[j]]
            c = best[j] + (k - j) * t * (t + overhead) + overhead * overhead
            if c < best[k]:
                best[k], cut[k] = c, j
    groups, k = [], n
    while k > 0:
        groups.append(order[cut[k]:k])
        k = cut[k]
    return groups[::-1]


def sequence_faces(sequence: Sequence[int], config: GPTConfig) -> tuple[torch.Tensor, bool]:
    """A generated sequence as whole faces: ``(N, D)`` int64 and whether it ended with END.

    Drops END and any trailing incomplete face (a sequence cut by ``max_new_tokens``).
    """
    s = list(sequence)
    finished = bool(s) and s[-1] == config.end_token
    if finished:
        s = s[:-1]
    d = config.tokens_per_face
    s = s[: len(s) - len(s) % d]
    return torch.tensor(s, dtype=torch.long).reshape(-1, d), finished
