"""MeshGPT's mesh transformer, top-down in one file (nanoGPT layout).

MeshGPT (Siddiqui et al., CVPR 2024), Sec. 3.2 "Mesh Generation with Transformers", Sec. 3.3 and
appendix "Architecture": a GPT-2-style decoder-only transformer (24 layers, 16 heads, width 768,
context 4608) predicts a mesh as the sequence of its faces' codebook indices, D = 6 per face, in
dataset order. Its inputs are not learned token embeddings but the frozen codebook embeddings
e(t) of the trained autoencoder (the paper's "w/o Encoder Features" ablation learns them
instead), projected to the model width, plus learned positional encodings of the face index and
of the slot inside the face, bookended by learned START and END embeddings. The naive baseline
(``tokens="coordinates"``, the paper's "w/o Learned Tokens") runs the same model on the 9
discretized coordinates of each face with a learned embedding per coordinate value.

Token ids and the sequence
--------------------------
``V = vocab_size``. Output classes ``0..V-2`` are values (codebook indices, or coordinate bins
``0..levels-1``), ``V-1`` is END (:attr:`GPTConfig.end_token`). The input side has one more id,
``V`` = START (:attr:`GPTConfig.start_token`), which is never predicted. ``-1`` means padding: as
a target it is ignored by the loss, as an input it is read as END.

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

Generation rules (:meth:`GPT.generate`, :meth:`GPT.beam_search`): END may only be chosen at a face
boundary (``p % D == 0``); at the last face the context or ``max_faces`` allows
(:attr:`GPTConfig.max_generated_faces`) END is the only choice.

Checkpoints are a directory: ``model.safetensors`` (weights and the frozen code table, a buffer)
and ``config.json`` ``{"format": "meshgpt-gpt", "version": 1, "config": {...}}``, checked by
:meth:`GPT.load`. The layout is the one :mod:`meshgpt_model.train.loop` writes, so a trainer given
:meth:`GPT.checkpoint_meta` as its model config writes checkpoints :meth:`GPT.load` reads.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import save_model
from torch import nn

from .face_rules import ban_repeated_faces, ruled_positions
from .weights import load_state

#: Name and version written to ``config.json``; :meth:`GPT.load` refuses others.
CHECKPOINT_FORMAT = "meshgpt-gpt"
CHECKPOINT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"

#: Target id ignored by the loss (and input id read as END).
IGNORE = -1
#: What a code's input embedding is made of (:attr:`GPTConfig.code_inputs`).
CODE_INPUTS = ("codebook", "learned", "both")
#: Coordinates per face in the ``tokens="coordinates"`` baseline (3 vertices x xyz).
COORDINATES_PER_FACE = 9


@dataclass(frozen=True)
class GPTConfig:
    """Sizes of :class:`GPT`; the defaults are the paper's (appendix "Architecture", Sec. 3.3).

    - ``tokens``: ``"codes"`` (the autoencoder's codebook indices, inputs are its frozen
      embeddings) or ``"coordinates"`` (the naive 9-per-face baseline, learned embeddings).
    - ``vocab_size``: output classes, values + END: ``codebook_size + 1`` (16385) for codes,
      ``levels + 1`` (129) for coordinates. Set from the autoencoder with
      :meth:`with_autoencoder`, or :meth:`with_coordinates`.
    - ``codes_per_face`` (D = 6) and ``code_dim`` (192): the autoencoder's; codes mode only.
    - ``levels`` (128): coordinate bins; coordinates mode only.
    - ``max_faces`` (800): the dataset's face limit (every stored variant has at most 800
      faces); the face-index table has ``max_faces + 1`` rows, the last for END's position.
    - ``context_length`` (4608), ``n_layer`` (24), ``n_head`` (16), ``n_embd`` (768): the paper's
      GPT2-medium-like transformer. 4608 positions hold 767 faces of codes (511 of coordinates);
      longer meshes are trained in windows and generation stops there. The ``paper-800``
      preset's 4802 positions (6 x 800 + START + END) hold the dataset's 800 faces whole.
    - ``dropout`` 0.0 and ``bias`` True: not in the paper; GPT-2 has biases, dropout is the
      usual knob against overfitting when finetuning on one category.
    - ``code_inputs`` ``"codebook"``: codes mode, each code's input is its frozen codebook
      embedding, projected (the paper's Sec. 3.3). ``"learned"``: a learned table per code index
      instead (the paper's "w/o Encoder Features" ablation). ``"both"``: their sum (not in the
      paper; the projected embedding carries the geometry, the learned row lets the model tell
      apart codes whose embeddings lie close, such as the small residual levels).
    - ``fine_layers`` 0: the paper's flat GPT, every layer over every token. N > 0: a
      hierarchical GPT (not in the paper; the layout of meshgpt-pytorch's ``MeshTransformer``):
      the ``n_layer`` blocks run over one token per face (a projection of the previous face's D
      token embeddings; START for the first), and N blocks over each face's D tokens, the
      first of them that face's trunk output, predict the face's tokens (or END). The same
      sequences, targets, sampling and cache interface; the trunk does 1/D of the flat work.
      It runs whole sequences (no windows), so ``context_length`` must hold the longest
      (``D x max_faces + 1``; :meth:`with_fine_layers` sets it).
    """

    tokens: str = "codes"
    vocab_size: int = 16385
    codes_per_face: int = 6
    code_dim: int = 192
    levels: int = 128
    max_faces: int = 800
    context_length: int = 4608
    n_layer: int = 24
    n_head: int = 16
    n_embd: int = 768
    dropout: float = 0.0
    bias: bool = True
    fine_layers: int = 0
    code_inputs: str = "codebook"

    def __post_init__(self):
        if self.code_inputs not in CODE_INPUTS:
            raise ValueError(f"code_inputs must be one of {CODE_INPUTS}, not {self.code_inputs!r}")
        if self.tokens not in ("codes", "coordinates"):
            raise ValueError(f"tokens must be 'codes' or 'coordinates', not {self.tokens!r}")
        if self.tokens == "coordinates" and self.vocab_size != self.levels + 1:
            raise ValueError(
                f"coordinates need vocab_size = levels + 1 ({self.levels + 1}), not {self.vocab_size}; "
                "use GPTConfig.with_coordinates(levels)"
            )
        if self.vocab_size < 2:
            raise ValueError("vocab_size counts the values and END, so it is at least 2")
        if self.n_embd % self.n_head:
            raise ValueError(f"n_embd ({self.n_embd}) must be a multiple of n_head ({self.n_head})")
        if self.context_length < self.tokens_per_face + 1:
            raise ValueError("context_length must hold at least one face and END")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError("dropout is a probability in [0, 1)")
        if self.fine_layers < 0:
            raise ValueError("fine_layers is 0 (the flat GPT) or a number of layers")
        if self.fine_layers and self.context_length < self.tokens_per_face * self.max_faces + 1:
            raise ValueError(
                f"the hierarchical GPT (fine_layers={self.fine_layers}) runs whole sequences: its context "
                f"must hold {self.tokens_per_face} x {self.max_faces} faces + 1 = "
                f"{self.tokens_per_face * self.max_faces + 1} positions, not {self.context_length} "
                "(GPTConfig.with_fine_layers sets it)"
            )

    # -- derived --------------------------------------------------------------------------------

    @property
    def tokens_per_face(self) -> int:
        """D: ``codes_per_face`` for codes, 9 for coordinates."""
        return self.codes_per_face if self.tokens == "codes" else COORDINATES_PER_FACE

    @property
    def num_values(self) -> int:
        """Value classes before END: the codebook size, or ``levels``."""
        return self.vocab_size - 1

    @property
    def end_token(self) -> int:
        return self.vocab_size - 1

    @property
    def start_token(self) -> int:
        """Input-only id of the START position (never a target)."""
        return self.vocab_size

    @property
    def max_generated_faces(self) -> int:
        """Most faces a generated sequence can have: its END position ``D * N`` must lie inside
        the context and the face table."""
        return min(self.max_faces, (self.context_length - 1) // self.tokens_per_face)

    # -- construction -----------------------------------------------------------------------------

    @classmethod
    def preset(cls, name: str) -> GPTConfig:
        """``"paper"``: the defaults above (codes of the paper's autoencoder); ``"paper-800"``:
        the same with a context of 4802, so that training and generation reach the dataset's
        800-face limit (the paper's 4608 stop at 767 faces). ``"tiny"``: a
        CPU-sized model for tests and smoke runs, sized for the autoencoder's ``"tiny"`` preset
        (codebook 4096, code_dim 32, D = 9)."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}")
        return PRESETS[name]

    def with_autoencoder(self, autoencoder_config) -> GPTConfig:
        """This config reading the codes of an :class:`~meshgpt_model.nn.autoencoder.AutoencoderConfig`."""
        return dataclasses.replace(
            self,
            tokens="codes",
            vocab_size=autoencoder_config.codebook_size + 1,
            code_dim=autoencoder_config.code_dim,
            codes_per_face=autoencoder_config.codes_per_face,
        )

    def with_coordinates(self, levels: int = 128) -> GPTConfig:
        """This config as the coordinate baseline: 9 tokens per face over ``levels`` bins."""
        return dataclasses.replace(self, tokens="coordinates", levels=levels, vocab_size=levels + 1,
                                   code_inputs="codebook")  # code_inputs: codes only

    def with_fine_layers(self, fine_layers: int) -> GPTConfig:
        """This config as the hierarchical GPT with ``fine_layers`` blocks over each face's
        tokens (0: flat, the context unchanged), its context the whole longest sequence."""
        if not fine_layers:
            return dataclasses.replace(self, fine_layers=0)
        return dataclasses.replace(
            self, fine_layers=fine_layers, context_length=self.tokens_per_face * self.max_faces + 1
        )

    @property
    def hierarchical(self) -> bool:
        return self.fine_layers > 0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> GPTConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown GPTConfig fields: {sorted(unknown)}")
        return cls(**d)


PRESETS = {
    "paper": GPTConfig(),
    # The paper's model with a context that holds the dataset's 800-face meshes whole: 6 x 800
    # codes + START + END = 4802 positions (the paper's 4608 hold 767 faces).
    "paper-800": GPTConfig(context_length=4802),
    # The autoencoder's tiny preset: 4,096 codes of 32, D = 9; a context of 256 faces + START
    # (the mini benchmark's shapes: median 132 faces, 93 % up to 256).
    "tiny": GPTConfig(
        vocab_size=4097, code_dim=32, codes_per_face=9, context_length=2305, n_layer=2, n_head=4, n_embd=128
    ),
    # The micro benchmark's (pipelines/micro_meshgpt.sh): low-poly shapes of at most 96 faces, the
    # micro autoencoder's 1,024 codes, D = 9; four layers, flat (the paper's layout: on learned
    # codes it learned about twice as fast per step as the hierarchical one), each code read as its
    # projected codebook embedding plus a learned row (62 % held-out token accuracy at step 1,000
    # against 44 % with the embedding alone; docs/micro_benchmark.md).
    "micro": GPTConfig(
        vocab_size=1025, code_dim=32, codes_per_face=9, max_faces=96, context_length=9 * 96 + 1, n_layer=4,
        n_head=4, n_embd=128, code_inputs="both"
    ),
}


# -------------------------------------------------------------------------------------------------
# Sequences and windows
# -------------------------------------------------------------------------------------------------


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


# -------------------------------------------------------------------------------------------------
# The transformer
# -------------------------------------------------------------------------------------------------


class KVCache:
    """Keys and values of every layer for incremental decoding.

    Buffers ``(B, nh, max_length, hs)`` per layer are allocated on first use in the dtype the
    layer produces (bf16 under autocast). ``length`` is the number of columns already stored.
    """

    def __init__(self, n_layer: int, max_length: int):
        self.max_length = max_length
        self.length = 0
        self.keys: list[torch.Tensor | None] = [None] * n_layer
        self.values: list[torch.Tensor | None] = [None] * n_layer

    def update(self, layer: int, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Store this call's ``(B, nh, T, hs)`` keys/values; return all of them so far."""
        b, nh, t, hs = k.shape
        end = self.length + t
        if end > self.max_length:
            raise RuntimeError(f"KV cache full: {end} > {self.max_length} columns")
        if self.keys[layer] is None:
            self.keys[layer] = k.new_empty(b, nh, self.max_length, hs)
            self.values[layer] = v.new_empty(b, nh, self.max_length, hs)
        self.keys[layer][:, :, self.length : end] = k
        self.values[layer][:, :, self.length : end] = v
        return self.keys[layer][:, :, :end], self.values[layer][:, :, :end]  # (B, nh, Tk, hs)

    def advance(self, t: int) -> None:
        self.length += t

    def reorder(self, index: torch.Tensor) -> None:
        """Keep (and repeat) batch rows ``index``, for beam search.

        Only the ``length`` filled columns are copied, once, straight into a fresh buffer of
        the same capacity (the paper-size cache holds 4608 columns of 24 layers, ~4 GB in fp32:
        copying all of it every beam step was the old cost; see ``bench/bench_beam.py``).
        """
        n = self.length
        for cache in (self.keys, self.values):
            for i, x in enumerate(cache):
                if x is None:
                    continue
                new = x.new_empty(len(index), *x.shape[1:])  # (A', nh, max_length, hs), columns past n unset
                torch.index_select(x[:, :, :n], 0, index, out=new[:, :, :n])
                cache[i] = new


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


class FaceCache:
    """The hierarchical GPT's incremental state: the trunk's keys/values over face tokens, the
    fine blocks' over the current face's tokens, the current face's token embeddings (pooled
    into the next face token when the face completes) and which face columns are real (left
    padding is not). ``length`` counts the flat columns seen, like :class:`KVCache`'s."""

    def __init__(self, n_layer: int, fine_layers: int, max_faces: int, tokens_per_face: int):
        self.trunk = KVCache(n_layer, max_faces)
        self.fine = KVCache(fine_layers, tokens_per_face)
        self.face_tokens: torch.Tensor | None = None  # (B, D, C)
        self.face_valid: torch.Tensor | None = None  # (B, faces so far)
        self.length = 0

    def new_face(self) -> None:
        """Start the next face's fine keys (the buffers are kept, their columns overwritten)."""
        self.fine.length = 0

    def reorder(self, index: torch.Tensor) -> None:
        """Keep (and repeat) batch rows ``index``, for beam search."""
        self.trunk.reorder(index)
        self.fine.reorder(index)
        self.face_tokens = self.face_tokens[index]
        self.face_valid = self.face_valid[index]


def _attention_mask(past: int, t: int, key_valid: torch.Tensor | None, device) -> torch.Tensor | None:
    """``(B or 1, 1, t, past + t)`` bool (True = may attend) for ``t`` new columns after ``past``
    cached ones, causal and (with ``key_valid (B, past + t)``) never to padding; None where plain
    causal attention is the same (no padding, and the queries are all the keys or one column)."""
    if key_valid is None and not (past > 0 and t > 1):
        return None
    tk = past + t
    cols = torch.arange(tk, device=device)
    q_cols = cols[past:]
    allowed = cols[None, :] <= q_cols[:, None]  # (Tq, Tk) causal
    if key_valid is not None:
        allowed = allowed[None] & key_valid[:, None, :]  # (B, Tq, Tk)
    # A padding column attends to itself, so no row is empty (an empty row is NaN, and a NaN
    # value poisons every query even at weight zero).
    allowed = allowed | (cols[None, :] == q_cols[:, None])
    return allowed.reshape(-1, 1, t, tk) if allowed.ndim == 3 else allowed[None, None]


class CausalSelfAttention(nn.Module):
    def __init__(self, config: GPTConfig):
        super().__init__()
        self.n_head, self.n_embd, self.dropout = config.n_head, config.n_embd, config.dropout
        self.c_attn = nn.Linear(config.n_embd, 3 * config.n_embd, bias=config.bias)
        self.c_proj = nn.Linear(config.n_embd, config.n_embd, bias=config.bias)
        self.resid_dropout = nn.Dropout(config.dropout)

    def forward(
        self,
        x: torch.Tensor,
        attn_mask: torch.Tensor | None = None,
        cache: KVCache | None = None,
        layer: int = 0,
    ) -> torch.Tensor:
        """``attn_mask`` ``(B, 1, Tq, Tk)`` bool (True = may attend) or None: then plain causal
        attention, which the caller uses only when the queries are all the keys (training, first
        cache fill) or a single new column that may see everything."""
        b, t, c = x.shape  # (B, T, C)
        q, k, v = self.c_attn(x).split(self.n_embd, dim=2)
        hs = c // self.n_head
        q = q.view(b, t, self.n_head, hs).transpose(1, 2)  # (B, nh, T, hs)
        k = k.view(b, t, self.n_head, hs).transpose(1, 2)  # (B, nh, T, hs)
        v = v.view(b, t, self.n_head, hs).transpose(1, 2)  # (B, nh, T, hs)
        if cache is not None:
            k, v = cache.update(layer, k, v)  # (B, nh, Tk, hs)
        dropout = self.dropout if self.training else 0.0
        if attn_mask is None:
            # is_causal without a mask lets GPUs use flash attention.
            y = F.scaled_dot_product_attention(q, k, v, dropout_p=dropout, is_causal=t > 1)
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=dropout)
        y = y.transpose(1, 2).contiguous().view(b, t, c)  # (B, T, C)
        return self.resid_dropout(self.c_proj(y))


class MLP(nn.Module):
    def __init__(self, config: GPTConfig):
        super().__init__()
        self.c_fc = nn.Linear(config.n_embd, 4 * config.n_embd, bias=config.bias)
        self.gelu = nn.GELU()
        self.c_proj = nn.Linear(4 * config.n_embd, config.n_embd, bias=config.bias)
        self.dropout = nn.Dropout(config.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(self.c_proj(self.gelu(self.c_fc(x))))


class Block(nn.Module):
    """Pre-LayerNorm transformer block (GPT-2)."""

    def __init__(self, config: GPTConfig):
        super().__init__()
        self.ln_1 = nn.LayerNorm(config.n_embd, bias=config.bias)
        self.attn = CausalSelfAttention(config)
        self.ln_2 = nn.LayerNorm(config.n_embd, bias=config.bias)
        self.mlp = MLP(config)

    def forward(self, x, attn_mask=None, cache=None, layer=0):
        x = x + self.attn(self.ln_1(x), attn_mask, cache, layer)
        return x + self.mlp(self.ln_2(x))


class GPT(nn.Module):
    """MeshGPT's transformer over code (or coordinate) sequences.

    Args:
        config: :class:`GPTConfig`.
        code_embeddings: codes mode, the autoencoder's codebook ``(codebook_size, code_dim)``
            (``autoencoder.quantizer.codebook``); stored as a buffer, frozen and saved with the
            model. May be given later with :meth:`set_code_embeddings` or come from
            :meth:`load`; :meth:`from_autoencoder` does both steps.
    """

    def __init__(self, config: GPTConfig, code_embeddings: torch.Tensor | None = None):
        super().__init__()
        self.config = config
        c = config
        if c.tokens == "codes":
            self.register_buffer("code_embeddings", torch.zeros(c.num_values, c.code_dim))
            if c.code_inputs != "learned":
                self.code_proj = nn.Linear(c.code_dim, c.n_embd, bias=c.bias)
            if c.code_inputs != "codebook":
                self.code_value_embedding = nn.Embedding(c.num_values, c.n_embd)
        else:
            self.value_embedding = nn.Embedding(c.num_values, c.n_embd)
        self.start_embedding = nn.Parameter(torch.zeros(c.n_embd))
        self.end_embedding = nn.Parameter(torch.zeros(c.n_embd))
        self.face_position = nn.Embedding(c.max_faces + 1, c.n_embd)
        self.slot_position = nn.Embedding(c.tokens_per_face, c.n_embd)
        self.drop = nn.Dropout(c.dropout)
        self.blocks = nn.ModuleList([Block(c) for _ in range(c.n_layer)])
        if c.hierarchical:
            # the face token: the previous face's D token embeddings, concatenated and projected
            self.face_proj = nn.Linear(c.tokens_per_face * c.n_embd, c.n_embd, bias=c.bias)
            self.ln_trunk = nn.LayerNorm(c.n_embd, bias=c.bias)
            self.fine_blocks = nn.ModuleList([Block(c) for _ in range(c.fine_layers)])
        self.ln_f = nn.LayerNorm(c.n_embd, bias=c.bias)
        # No weight tying: the inputs are projected frozen embeddings, not a learned table.
        self.lm_head = nn.Linear(c.n_embd, c.vocab_size, bias=False)

        self.apply(self._init_weights)
        for name, p in self.named_parameters():
            if name.endswith("c_proj.weight"):  # GPT-2: scale residual projections by depth
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * (c.n_layer + c.fine_layers)))
        nn.init.normal_(self.start_embedding, std=0.02)
        nn.init.normal_(self.end_embedding, std=0.02)

        self._code_embeddings_set = c.tokens != "codes"
        #: Recompute each block's activations in the backward pass instead of keeping them
        #: (``train gpt --activation-checkpointing``): memory for time, the same arithmetic.
        self.activation_checkpointing = False
        self.register_load_state_dict_post_hook(self._after_load)
        if code_embeddings is not None:
            self.set_code_embeddings(code_embeddings)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.Embedding):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)

    @staticmethod
    def _after_load(module: GPT, incompatible) -> None:
        if module.config.tokens == "codes" and "code_embeddings" not in incompatible.missing_keys:
            module._code_embeddings_set = True

    @classmethod
    def from_autoencoder(cls, autoencoder, config: GPTConfig | None = None) -> GPT:
        """A model for ``autoencoder``'s codes: ``config`` (default the paper preset) with the
        autoencoder's vocabulary, and a copy of its codebook as the frozen input table."""
        config = (config or GPTConfig.preset("paper")).with_autoencoder(autoencoder.config)
        table = autoencoder.quantizer.codebook.detach().float().cpu()
        return cls(config, table)

    def set_code_embeddings(self, table: torch.Tensor) -> None:
        """Copy the frozen ``(codebook_size, code_dim)`` input table into the model."""
        if self.config.tokens != "codes":
            raise ValueError("the coordinates model has no code embeddings")
        want = (self.config.num_values, self.config.code_dim)
        if tuple(table.shape) != want:
            raise ValueError(f"code embeddings must be {want}, not {tuple(table.shape)}")
        with torch.no_grad():
            self.code_embeddings.copy_(table.detach())
        self._code_embeddings_set = True

    def sampling_compile_targets(self) -> list[nn.Module]:
        """What ``sample --compile`` compiles: each block's MLP and the output head. Not the
        attention: it writes into the Python-side :class:`KVCache`, whose growing ``length``
        would be a guard and recompile the graph at every generated token."""
        return [block.mlp for block in self.blocks] + [b.mlp for b in getattr(self, "fine_blocks", [])] + [self.lm_head]

    def new_cache(self, max_length: int) -> KVCache | FaceCache:
        """An empty incremental-decoding cache for sequences of up to ``max_length`` columns."""
        c = self.config
        if c.hierarchical:
            return FaceCache(c.n_layer, c.fine_layers, max_length // c.tokens_per_face + 2, c.tokens_per_face)
        return KVCache(c.n_layer, max_length)

    def flops_per_token(self) -> float:
        """Training FLOPs per predicted token (forward + backward), nanoGPT's estimate (PaLM
        appendix B): 6 per weight that the token passes, plus 12 L C T for attention over a
        full context T. The hierarchical trunk runs once per face: its weights and its
        attention over ``context / D`` face columns count 1/D per token; the fine blocks attend
        over D columns."""
        c = self.config
        n = sum(p.numel() for p in self.parameters() if p.requires_grad)
        if not c.hierarchical:
            return 6.0 * n + 12.0 * c.n_layer * c.n_embd * c.context_length
        d = c.tokens_per_face
        trunk = sum(p.numel() for p in self.blocks.parameters()) + sum(p.numel() for p in self.face_proj.parameters())
        faces = c.context_length / d
        return (6.0 * (n - trunk) + 6.0 * trunk / d + 12.0 * c.n_layer * c.n_embd * faces / d
                + 12.0 * c.fine_layers * c.n_embd * d)

    def num_parameters(self) -> int:
        """Trained parameters (the frozen code table is a buffer and not counted)."""
        return sum(p.numel() for p in self.parameters())

    # ---------------------------------------------------------------------------------------
    # The network
    # ---------------------------------------------------------------------------------------

    def _embed(self, idx: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        """Input embeddings. idx ``(B, T)`` in ``-1..V`` and absolute positions ``(B, T)`` -> ``(B, T, C)``."""
        c = self.config
        x = self._token_embed(idx)
        d = c.tokens_per_face
        positions = positions.clamp_min(0)  # left padding in batched generation
        face = (positions // d).clamp_max(c.max_faces)  # (B, T); clamped only past a sequence's END
        x = x + self.face_position(face) + self.slot_position(positions % d)
        return self.drop(x)

    def _token_embed(self, idx: torch.Tensor) -> torch.Tensor:
        """Token embeddings without positions: idx ``(B, T)`` -> ``(B, T, C)``; END and padding
        (-1) read the END vector, START the START vector."""
        c = self.config
        if c.tokens == "codes":
            if not self._code_embeddings_set and c.code_inputs != "learned":
                raise RuntimeError(
                    "the code embedding table was never set: pass the autoencoder's codebook "
                    "(GPT.from_autoencoder, set_code_embeddings) or load a checkpoint"
                )
            index = idx.clamp(0, c.num_values - 1)
            x = 0.0
            if c.code_inputs != "learned":
                x = self.code_proj(self.code_embeddings[index])  # (B, T, C) from (B, T, code_dim)
            if c.code_inputs != "codebook":
                x = x + self.code_value_embedding(index)  # (B, T, C)
        else:
            x = self.value_embedding(idx.clamp(0, c.num_values - 1))  # (B, T, C)
        # torch.where keeps both special embeddings in the graph even when a batch lacks them.
        x = torch.where(((idx == c.end_token) | (idx < 0))[..., None], self.end_embedding, x)
        return torch.where((idx == c.start_token)[..., None], self.start_embedding, x)

    def _run(
        self,
        idx: torch.Tensor,
        positions: torch.Tensor,
        cache: KVCache | None = None,
        key_valid: torch.Tensor | None = None,
        head: bool = True,
    ) -> torch.Tensor:
        """Logits of ``idx (B, T)`` at absolute ``positions (B, T)`` -> ``(B, T, V)``; with
        ``head=False`` the final hidden states ``(B, T, C)`` (after ``ln_f``) instead.

        ``cache``: earlier columns, extended by these. ``key_valid (B, Tk)`` bool over all columns
        (cached + these): False for left padding, which no real column attends to.
        """
        if not self.config.hierarchical:
            x = self._run_flat(idx, positions, cache, key_valid)
        elif cache is None or cache.length == 0:
            x = self._run_faces(idx, positions, cache)
        else:
            x = self._step_faces(idx, positions, cache)
        x = self.ln_f(x)
        return self.lm_head(x) if head else x  # (B, T, V) or (B, T, C)

    def _run_flat(self, idx, positions, cache: KVCache | None, key_valid) -> torch.Tensor:
        """The paper's GPT: every block over every column -> ``(B, T, C)`` before ``ln_f``."""
        t = idx.shape[1]
        past = cache.length if cache is not None else 0
        attn_mask = _attention_mask(past, t, key_valid, idx.device)
        x = self._embed(idx, positions)  # (B, T, C)
        for i, block in enumerate(self.blocks):
            x = self._block(block, x, attn_mask, cache, i)
        if cache is not None:
            cache.advance(t)
        return x

    def _block(self, block: Block, x: torch.Tensor, attn_mask=None, cache=None, layer: int = 0) -> torch.Tensor:
        """``block(x, ...)``, through ``torch.utils.checkpoint`` when :attr:`activation_checkpointing`
        is on and gradients are being recorded (training: no cache). The random-number state is
        replayed in the recomputation, so dropout draws the same masks."""
        if self.activation_checkpointing and cache is None and self.training and torch.is_grad_enabled():
            from torch.utils.checkpoint import checkpoint

            return checkpoint(block, x, attn_mask, None, layer, use_reentrant=False)
        return block(x, attn_mask, cache, layer)

    #: The training loss computes the output layer in chunks of about this many logits
    #: (rows x V, fp32: 64 MB), never all of them at once (:class:`LinearCrossEntropy`).
    LOSS_CHUNK_LOGITS = 1 << 24

    def _head_loss(self, hidden: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """Summed cross-entropy of the output layer over ``hidden (N, C)`` against ``targets (N,)``."""
        rows = max(1, self.LOSS_CHUNK_LOGITS // self.config.vocab_size)
        return linear_cross_entropy(hidden, self.lm_head.weight, targets, rows)

    def _run_faces(self, idx: torch.Tensor, positions: torch.Tensor, cache: FaceCache | None) -> torch.Tensor:
        """The hierarchical GPT over whole sequences from START: ``idx (B, T)`` whose first
        column is at position <= 0 on a face boundary (left padding, whole faces of it, before
        START) -> fine hidden states ``(B, T, C)`` before ``ln_f``. With an empty ``cache``,
        fills it for :meth:`_step_faces`.

        Flat column j (position p) is slot ``p % D`` of face ``p // D``. Face k's trunk input is
        START (k = 0) or the projection of face k-1's D token embeddings, columns
        ``(k-1)D+1 .. kD``; the fine blocks see, per face, the trunk output at slot 0 and the
        tokens of columns ``kD+1 .. kD+D-1`` after it, causally, and predict the same targets
        as the flat GPT's columns ``kD .. kD+D-1``.
        """
        c = self.config
        d = c.tokens_per_face
        b, t = idx.shape
        first = positions[:, 0]
        if bool((first > 0).any()) or bool((first % d != 0).any()):
            raise ValueError(
                "the hierarchical GPT runs whole sequences from START (the first column at position 0, "
                "or left padding of whole faces before it), not windows"
            )
        n_faces = -(-t // d)
        tok = self._token_embed(idx)  # (B, T, C)
        face = first[:, None] // d + torch.arange(n_faces, device=idx.device)[None, :]  # (B, F) face index
        pooled = self.face_proj(tok[:, 1 : (n_faces - 1) * d + 1].reshape(b, n_faces - 1, d * c.n_embd))  # (B, F-1, C)
        coarse = torch.cat([self.start_embedding.expand(b, 1, -1), pooled], dim=1)  # (B, F, C)
        coarse = torch.where((face == 0)[..., None], self.start_embedding, coarse)
        coarse = self.drop(coarse + self.face_position(face.clamp(0, c.max_faces)))
        face_valid = face >= 0  # (B, F)
        key_valid = None if bool(face_valid.all()) else face_valid
        mask = _attention_mask(0, n_faces, key_valid, idx.device)
        trunk = cache.trunk if cache is not None else None
        for i, block in enumerate(self.blocks):
            coarse = self._block(block, coarse, mask, trunk, i)
        h = self.ln_trunk(coarse)  # (B, F, C)
        fine = F.pad(tok[:, 1:], (0, 0, 0, n_faces * d - (t - 1)))  # (B, F*D, C), slot 1.. of each face
        fine = fine.reshape(b, n_faces, d, c.n_embd)
        fine = torch.cat([h[:, :, None], fine[:, :, : d - 1]], dim=2)  # (B, F, D, C)
        fine = self.drop(fine + self.slot_position.weight)
        x = fine.reshape(b * n_faces, d, c.n_embd)
        for block in self.fine_blocks:
            x = self._block(block, x)
        x = x.reshape(b, n_faces * d, c.n_embd)[:, :t]  # (B, T, C)
        if cache is not None:
            cache.trunk.advance(n_faces)
            cache.face_valid = face_valid
            filled = t - (n_faces - 1) * d  # columns of the last face so far (its slot 0 first)
            cache.face_tokens = tok.new_zeros(b, d, c.n_embd)
            cache.face_tokens[:, : filled - 1] = tok[:, (n_faces - 1) * d + 1 :]
            cache.new_face()
            y = fine[:, -1, :filled]  # (B, filled, C): the last face again, to fill the fine cache
            for i, block in enumerate(self.fine_blocks):
                y = block(y, None, cache.fine, i)
            cache.fine.advance(filled)
            cache.length = t
        return x

    def _step_faces(self, idx: torch.Tensor, positions: torch.Tensor, cache: FaceCache) -> torch.Tensor:
        """One new column ``idx (B, 1)`` after :meth:`_run_faces` filled ``cache``: the slot-0
        column completes a face (pooled, one trunk step, a fresh fine cache), any other adds to
        the current face. -> ``(B, 1, C)`` before ``ln_f``."""
        c = self.config
        d = c.tokens_per_face
        if idx.shape[1] != 1:
            raise ValueError("the hierarchical GPT's cache takes one column at a time")
        slot = positions[:, 0] % d
        if bool((slot != slot[0]).any()):
            raise ValueError("every row of a cached batch must be at the same slot of its face")
        s = int(slot[0])
        tok = self._token_embed(idx)  # (B, 1, C)
        if s == 0:  # the last token of face f-1: the face is complete
            cache.face_tokens[:, d - 1] = tok[:, 0]
            face = (positions[:, :1] // d).clamp(0, c.max_faces)  # (B, 1)
            x = self.face_proj(cache.face_tokens.reshape(len(idx), 1, d * c.n_embd)) + self.face_position(face)
            cache.face_valid = torch.cat([cache.face_valid, cache.face_valid.new_ones(len(idx), 1)], dim=1)
            key_valid = None if bool(cache.face_valid.all()) else cache.face_valid
            mask = _attention_mask(cache.trunk.length, 1, key_valid, idx.device)
            for i, block in enumerate(self.blocks):
                x = block(x, mask, cache.trunk, i)
            cache.trunk.advance(1)
            x = self.ln_trunk(x) + self.slot_position.weight[0]
            cache.new_face()  # face_tokens needs no clearing: the next D steps overwrite every slot
        else:
            cache.face_tokens[:, s - 1] = tok[:, 0]
            x = tok + self.slot_position.weight[s]
        for i, block in enumerate(self.fine_blocks):
            x = block(x, None, cache.fine, i)
        cache.fine.advance(1)
        cache.length += 1
        return x

    def forward(
        self,
        tokens: torch.Tensor,
        targets: torch.Tensor | None = None,
        start_position: int | torch.Tensor = 0,
        cache: KVCache | None = None,
        logits: bool = True,
        reduction: str = "mean",
        target_index: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """Next-token logits and loss.

        Args:
            tokens: ``(B, T)`` int64 inputs, ``[START, s_0, ...]`` (:func:`training_example`) or a
                window of them; ``-1`` = padding. ``T <= context_length``.
            targets: ``(B, T)`` int64, the token each position predicts, ``-1`` = ignore.
            start_position: absolute position of column 0, an int or ``(B,)`` per sample (a
                window's ``start``, see :func:`training_windows`).
            cache: a :class:`KVCache` holding earlier columns of these sequences (then
                ``start_position`` should be ``cache.length``) and extended by these.

            logits: False (training) returns no logits and runs the output layer only at the
                positions with a target (padding and ignored targets skip the ``V``-way layer
                and its softmax; the loss is the same).
            reduction: "mean" (over targets != -1) or "sum" (to add batches of several calls).
            target_index: with ``logits=False``, the positions of the targets != -1 in the
                ``(B * T)`` flattening, ``(M,)`` int64, when the caller knows them (training
                does, from the sequences' lengths): found from ``targets`` otherwise, a
                boolean mask that makes a GPU wait for its count.

        Returns ``logits (B, T, V)`` (None with ``logits=False``) and the cross-entropy over
        targets != -1 (None without targets; 0 when every target is ignored).
        """
        if reduction not in ("mean", "sum"):
            raise ValueError(f"reduction must be 'mean' or 'sum', not {reduction!r}")
        if not logits and targets is None:
            raise ValueError("logits=False needs targets: there would be nothing to return")
        b, t = tokens.shape
        if t > self.config.context_length:
            raise ValueError(f"{t} positions exceed the context of {self.config.context_length}")
        start = torch.as_tensor(start_position, dtype=torch.long, device=tokens.device).reshape(-1, 1)
        positions = start + torch.arange(t, device=tokens.device)[None, :]  # (B or 1, T)
        out = self._run(tokens, positions.expand(b, t), cache, head=logits)  # (B, T, V) or (B, T, C)
        if targets is None:
            return out, None
        flat = targets.reshape(-1)
        if logits:
            total = F.cross_entropy(out.reshape(-1, out.shape[-1]).float(), flat, ignore_index=IGNORE, reduction="sum")
        else:
            if target_index is None:
                target_index = (flat != IGNORE).nonzero().squeeze(1)
            hidden = out.reshape(-1, out.shape[-1]).index_select(0, target_index)
            total = self._head_loss(hidden, flat.index_select(0, target_index))
        loss = total if reduction == "sum" else total / (flat != IGNORE).sum().clamp_min(1)
        return (out if logits else None), loss

    # ---------------------------------------------------------------------------------------
    # Generation
    # ---------------------------------------------------------------------------------------

    def constrain_logits(self, logits: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        """Apply the sequence rules to logits ``(B, V)`` predicting tokens at ``positions (B,)``:
        END only at a face boundary, and only END at the last face allowed
        (:attr:`GPTConfig.max_generated_faces`)."""
        c = self.config
        boundary = positions % c.tokens_per_face == 0  # (B,)
        force_end = boundary & (positions // c.tokens_per_face >= c.max_generated_faces)
        logits = logits.clone()
        logits[:, c.end_token] = logits[:, c.end_token].masked_fill(~boundary, float("-inf"))
        logits[:, : c.end_token] = logits[:, : c.end_token].masked_fill(force_end[:, None], float("-inf"))
        return logits

    def _prefixes(self, prefix, batch_size: int) -> list[list[int]]:
        c = self.config
        if hasattr(prefix, "tolist"):  # a tensor or an array
            prefix = prefix.tolist()
        if prefix is None:
            prefixes = [[] for _ in range(batch_size)]
        elif len(prefix) == 0 or not hasattr(prefix[0], "__len__"):
            prefixes = [[int(t) for t in prefix] for _ in range(batch_size)]  # one, shared
        else:
            prefixes = [[int(t) for t in (p.tolist() if hasattr(p, "tolist") else p)] for p in prefix]
            if len(prefixes) != batch_size:
                raise ValueError(f"{len(prefixes)} prefixes for a batch of {batch_size}")
        for p in prefixes:
            if len(p) % c.tokens_per_face:
                raise ValueError(f"a prefix must be whole faces of {c.tokens_per_face} tokens, not {len(p)}")
            if len(p) // c.tokens_per_face > c.max_generated_faces:
                raise ValueError(f"a prefix of {len(p) // c.tokens_per_face} faces exceeds {c.max_generated_faces}")
            if p and (min(p) < 0 or max(p) >= c.num_values):
                raise ValueError(f"prefix tokens must lie in 0..{c.num_values - 1} (no END)")
        return prefixes

    @staticmethod
    def _choose(logits: torch.Tensor, temperature: float, top_k, top_p, generator) -> torch.Tensor:
        """One token per row of ``(B, V)`` constrained logits."""
        if temperature == 0:
            return logits.argmax(-1)
        logits = logits.float() / temperature
        if top_k is not None:
            kth = torch.topk(logits, min(top_k, logits.shape[-1]), dim=-1).values[:, -1:]  # (B, 1)
            logits = logits.masked_fill(logits < kth, float("-inf"))
        if top_p is not None:
            sorted_logits, order = torch.sort(logits, descending=True, dim=-1)
            cumulative = sorted_logits.softmax(-1).cumsum(-1)
            drop = cumulative - sorted_logits.softmax(-1) >= top_p  # mass before this token already >= p
            drop[:, 0] = False
            logits = logits.masked_fill(drop.scatter(1, order, drop), float("-inf"))
        probs = logits.softmax(-1)
        return torch.multinomial(probs, 1, generator=generator)[:, 0]

    @torch.no_grad()
    def generate(
        self,
        batch_size: int,
        max_new_tokens: int,
        temperature: float = 1.0,
        top_k: int | None = None,
        top_p: float | None = None,
        prefix: Sequence[int] | Sequence[Sequence[int]] | None = None,
        use_cache: bool = True,
        generator: torch.Generator | None = None,
        distinct_faces: bool = False,
        near: int = 0,
    ) -> list[list[int]]:
        """Sample ``batch_size`` sequences, all advancing together.

        Args:
            max_new_tokens: tokens to add after the prefix (END included); a sequence that runs
                out before END is returned without it, possibly ending mid-face.
            temperature: 0 = greedy argmax (then ``top_k``/``top_p`` do nothing).
            top_k, top_p: keep the k likeliest tokens / the smallest set holding mass ``top_p``.
            prefix: whole faces of a partial mesh to continue (shape completion): one list for
                all samples or one per sample (lengths may differ; they are left-padded).
            use_cache: KV cache (one new column per step) or a full forward per step; both give
                the same sequences.
            generator: a ``torch.Generator`` on the model's device, for reproducible sampling.
            distinct_faces: never complete a face that repeats an earlier one
                (:mod:`meshgpt_model.nn.face_rules`; ``near``: its
                :func:`~meshgpt_model.nn.face_rules.repeated_face_tokens` option); the sequences
                agree with the unconstrained ones up to the first token the rule removes.

        Returns one list of ints per sample: the prefix, then the sampled tokens, ending with
        END (``config.end_token``) when the model stopped. :func:`sequence_faces` turns one into
        ``(N, D)`` faces.
        """
        c = self.config
        if batch_size < 1:
            raise ValueError("batch_size must be at least 1")
        was_training = self.training
        self.eval()
        try:
            device = self.lm_head.weight.device
            prefixes = self._prefixes(prefix, batch_size)
            lengths = torch.tensor([len(p) for p in prefixes], device=device)  # (B,)
            width = int(lengths.max()) + 1  # START + longest prefix
            pad = width - 1 - lengths  # (B,) left padding
            idx = torch.full((batch_size, width), IGNORE, dtype=torch.long, device=device)
            for b, p in enumerate(prefixes):
                idx[b, int(pad[b])] = c.start_token
                idx[b, int(pad[b]) + 1 :] = torch.tensor(p, dtype=torch.long)
            positions = torch.arange(width, device=device)[None, :] - pad[:, None]  # (B, T)
            padded = bool((pad > 0).any())
            key_valid = positions >= 0 if padded else None  # (B, T)

            longest = c.max_generated_faces * c.tokens_per_face + 1  # positions up to END
            steps = max(0, min(max_new_tokens, longest - int(lengths.min())))
            cache = self.new_cache(width + steps) if use_cache else None
            out = [list(p) for p in prefixes]
            if steps == 0:
                return out
            logits = self._run(idx, positions, cache, key_valid)[:, -1]  # (B, V)
            next_pos = lengths.clone()  # (B,) the position the last logits predict
            finished = torch.zeros(batch_size, dtype=torch.bool, device=device)
            for step in range(steps):
                logits = self.constrain_logits(logits, next_pos)
                if distinct_faces:
                    closing = (ruled_positions(next_pos, c.tokens_per_face, near) & ~finished).nonzero()
                    if len(closing):
                        logits = ban_repeated_faces(logits, out, c.tokens_per_face, closing[:, 0].tolist(), near)
                token = self._choose(logits, temperature, top_k, top_p, generator)  # (B,)
                token = token.masked_fill(finished, c.end_token)
                for b, (t, done) in enumerate(zip(token.tolist(), finished.tolist())):
                    if not done:
                        out[b].append(t)
                finished |= token == c.end_token
                if bool(finished.all()) or step == steps - 1:
                    break
                next_pos = next_pos + 1
                if key_valid is not None:
                    key_valid = torch.cat([key_valid, key_valid.new_ones(batch_size, 1)], dim=1)
                if cache is not None:
                    logits = self._run(token[:, None], next_pos[:, None], cache, key_valid)[:, -1]
                else:
                    idx = torch.cat([idx, token[:, None]], dim=1)
                    positions = torch.cat([positions, next_pos[:, None]], dim=1)
                    logits = self._run(idx, positions, None, key_valid)[:, -1]
            return out
        finally:
            self.train(was_training)

    @torch.no_grad()
    def beam_search(
        self,
        width: int,
        max_new_tokens: int,
        prefix: Sequence[int] | None = None,
        num_return: int = 1,
        temperature: float = 0.0,
        generator: torch.Generator | None = None,
        length_penalty: float | None = None,
        distinct_faces: bool = False,
        near: int = 0,
    ) -> list[tuple[list[int], float]]:
        """Beam search over the constrained distribution (the paper's "beam sampling").

        Keeps ``width`` unfinished beams; each step scores every extension of every beam by its
        total log-probability under the rules of :meth:`generate` (the constrained
        distribution, renormalised) and keeps the ``width`` best that do not end. When a beam
        ends depends on ``length_penalty``:

        - ``None`` (the default; the authors' ``generate_with_beamsearch`` in audi/MeshGPT): a
          beam ends only when END is the single best candidate of the step, all beams' extensions
          together (for ``num_return`` > 1: when its END outranks every continuation of the step);
          the search returns once ``num_return`` beams ended so. END candidates ranked below a
          continuation are kept as backups, used only when ``max_new_tokens`` runs out first. Ending on *any* likely END instead returns the shortest plausible mesh:
          every added token lowers a total log-probability, so an early END outscores every
          longer continuation.
        - a number ``a`` >= 0: every END candidate finishes its beam, and finished sequences are
          ranked by ``log_prob / L ** a`` (``L``: tokens after the prefix, END included); the
          search stops once no unfinished beam can still reach the ``num_return``-th best
          finished score. ``a = 0`` is the likeliest sequence of all (MAP), with the bias to
          short meshes above; ``a = 1`` ranks by the mean log-probability per token.

        ``temperature`` > 0 makes the kept beams random: they are the best by log-probability
        plus ``temperature`` x Gumbel noise accumulated along the beam (drawn from
        ``generator``), so each call with a fresh generator state explores another part of the
        distribution (the authors instead prompt each beam search with a few faces of a training
        shape: pass them as ``prefix``). ``temperature`` 0 is deterministic. ``distinct_faces``,
        ``near``: as in :meth:`generate`, per beam.

        Returns up to ``num_return`` ``(tokens, log_prob)``, best first: tokens as
        :meth:`generate` returns them (prefix, codes, END), log_prob of the tokens after the
        prefix. If ``max_new_tokens`` runs out, backups and then unfinished beams fill the list.
        """
        c = self.config
        if width < 1 or num_return < 1 or num_return > width:
            raise ValueError("need 1 <= num_return <= width")
        if temperature < 0:
            raise ValueError("temperature must be >= 0")
        if length_penalty is not None and length_penalty < 0:
            raise ValueError("length_penalty must be >= 0 (or None for the authors' end rule)")
        was_training = self.training
        self.eval()
        try:
            device = self.lm_head.weight.device
            start = self._prefixes(prefix, 1)[0]
            p0 = len(start)
            longest = c.max_generated_faces * c.tokens_per_face + 1
            steps = max(0, min(max_new_tokens, longest - p0))
            if steps == 0:
                return [(start, 0.0)]

            def normalised(score: float, length: int) -> float:
                return score / length ** length_penalty if length_penalty else score

            cache = self.new_cache(p0 + 1 + steps)
            idx = torch.tensor([[c.start_token, *start]], dtype=torch.long, device=device)
            logits = self._run(idx, torch.arange(p0 + 1, device=device)[None], cache)[:, -1]  # (1, V)
            alive: list[list[int]] = [list(start)]
            scores = torch.zeros(1, device=device)  # (A,) true log-probabilities
            noisy = torch.zeros(1, device=device)  # (A,) the selection scores (= scores at temperature 0)
            ended: list[tuple[list[int], float]] = []  # returned: ended by the rule in force
            backups: list[tuple[list[int], float]] = []  # the authors' rule: END, not the step's best
            for step in range(steps):
                length = step + 1  # tokens after the prefix once this step's token is added
                pos = torch.full((len(alive),), p0 + step, dtype=torch.long, device=device)
                constrained = self.constrain_logits(logits, pos)
                if distinct_faces and ruled_positions(p0 + step, c.tokens_per_face, near):
                    constrained = ban_repeated_faces(constrained, alive, c.tokens_per_face, near=near)
                logp = constrained.float().log_softmax(-1)  # (A, V)
                candidates = (scores[:, None] + logp).reshape(-1)  # (A * V,)
                selection = (noisy[:, None] + logp).reshape(-1)  # (A * V,)
                if temperature > 0:
                    u = torch.rand(selection.shape, device=device, generator=generator)
                    gumbel = -torch.log(-torch.log(u.clamp(1e-20, 1.0 - 1e-7)))
                    selection = selection + temperature * gumbel
                # At most one END per beam, so 2 * width candidates hold width unfinished ones.
                best = torch.topk(selection, min(2 * width, selection.numel()))
                origins, tokens, new_scores, new_noisy = [], [], [], []
                true_scores = candidates[best.indices].tolist()
                for sel, flat, score in zip(best.values.tolist(), best.indices.tolist(), true_scores):
                    if sel == float("-inf"):
                        break
                    beam, token = divmod(flat, c.vocab_size)
                    if token == c.end_token:
                        entry = (alive[beam] + [token], score)
                        if length_penalty is None and origins:  # a continuation ranks above it
                            backups.append(entry)
                        else:
                            ended.append(entry)
                    elif len(origins) < width:
                        origins.append(beam)
                        tokens.append(token)
                        new_scores.append(score)
                        new_noisy.append(sel)
                if length_penalty is not None:
                    ended = sorted(ended, key=lambda f: -normalised(f[1], len(f[0]) - p0))[:width]
                if not origins:  # every beam had to end (the face limit)
                    alive, scores = [], scores[:0]
                    break
                alive = [alive[o] + [t] for o, t in zip(origins, tokens)]
                scores = torch.tensor(new_scores, device=device)
                noisy = torch.tensor(new_noisy, device=device)
                if len(ended) >= num_return:
                    if length_penalty is None:
                        break
                    # The best an unfinished beam can still reach: its log-probability only falls,
                    # and the longest length it can have divides it the most.
                    reachable = normalised(max(new_scores), steps)
                    if reachable <= normalised(ended[num_return - 1][1], len(ended[num_return - 1][0]) - p0):
                        break
                if step == steps - 1:
                    break
                cache.reorder(torch.tensor(origins, device=device))
                token_ids = torch.tensor(tokens, device=device)[:, None]  # (A, 1)
                next_pos = torch.full((len(origins), 1), p0 + step + 1, dtype=torch.long, device=device)
                logits = self._run(token_ids, next_pos, cache)[:, -1]
            unfinished = sorted([(a, float(s)) for a, s in zip(alive, scores.tolist())], key=lambda f: -f[1])
            return (ended + sorted(backups, key=lambda f: -f[1]) + unfinished)[:num_return]
        finally:
            self.train(was_training)

    # ---------------------------------------------------------------------------------------
    # Checkpoints
    # ---------------------------------------------------------------------------------------

    def checkpoint_meta(self) -> dict:
        """The ``config.json`` contents: format, version and config."""
        return {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "config": self.config.to_dict()}

    def save(self, directory: str | Path) -> Path:
        """Write ``model.safetensors`` (weights and the code table) and ``config.json``."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        save_model(self, str(directory / WEIGHTS_FILE), metadata={"format": CHECKPOINT_FORMAT})
        (directory / CONFIG_FILE).write_text(json.dumps(self.checkpoint_meta(), indent=2) + "\n")
        return directory

    @classmethod
    def load(cls, directory: str | Path, device: str | torch.device = "cpu", dtype: torch.dtype | None = None) -> GPT:
        """Rebuild a model from :meth:`save`'s directory, in eval mode, on ``device``; ``dtype``
        (``torch.bfloat16`` for sampling) casts its weights as they are read. Built on the meta
        device and filled one tensor at a time: loading holds one copy of the weights."""
        directory = Path(directory)
        meta = json.loads((directory / CONFIG_FILE).read_text())
        if meta.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{directory} is not a {CHECKPOINT_FORMAT} checkpoint (format {meta.get('format')!r})")
        if meta.get("version") != CHECKPOINT_VERSION:
            raise ValueError(
                f"{directory} has checkpoint version {meta.get('version')!r}; "
                f"this code reads version {CHECKPOINT_VERSION}"
            )
        with torch.device("meta"):
            model = cls(GPTConfig.from_dict(meta["config"]))
        load_state(model, directory / WEIGHTS_FILE, dtype=dtype)
        return model.to(device).eval()
