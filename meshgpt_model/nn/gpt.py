"""MeshGPT's transformer: its config and its modules (the layout of nanoGPT's ``model.py``).

MeshGPT (Siddiqui et al., CVPR 2024), Sec. 3.2 "Mesh Generation with Transformers", Sec. 3.3 and
appendix "Architecture": a GPT-2-style decoder-only transformer (24 layers, 16 heads, width 768,
context 4608) predicts a mesh as the sequence of its faces' codebook indices, D = 6 per face, in
dataset order. Its inputs are not learned token embeddings but the frozen codebook embeddings
e(t) of the trained autoencoder (the paper's "w/o Encoder Features" ablation learns them
instead), projected to the model width, plus learned positional encodings of the face index and
of the slot inside the face, bookended by learned START and END embeddings. The naive baseline
(``tokens="coordinates"``, the paper's "w/o Learned Tokens") runs the same model on the 9
discretized coordinates of each face with a learned embedding per coordinate value.

Beside it: the token ids, the sequence layout and training examples in
:mod:`~meshgpt_model.nn.sequences`; sampling and beam search in
:mod:`~meshgpt_model.nn.generation`; the decoding caches in :mod:`~meshgpt_model.nn.caches`; the
chunked output loss in :mod:`~meshgpt_model.nn.losses`; presets in :mod:`meshgpt_model.presets`.

Checkpoints are a directory: ``model.safetensors`` (weights and the frozen code table, a buffer)
and ``config.json`` ``{"format": "meshgpt-gpt", "version": 1, "config": {...}}``, checked by
:meth:`GPT.load`. The layout is the one :mod:`meshgpt_model.train.loop` writes, so a trainer given
:meth:`GPT.checkpoint_meta` as its model config writes checkpoints :meth:`GPT.load` reads.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from meshgpt_data.formats.limits import MAX_FACES

from .. import presets
from .caches import FaceCache, KVCache, attention_mask
from .checkpoints import WEIGHTS_FILE, checkpoint_meta, read_model_config, save_model_dir
from .generation import GenerationMixin
from .hierarchical import HierarchicalMixin
from .losses import linear_cross_entropy
from .sequences import IGNORE
from .weights import load_state

#: Name and version written to ``config.json``; :meth:`GPT.load` refuses others.
CHECKPOINT_FORMAT = "meshgpt-gpt"
CHECKPOINT_VERSION = 1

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
    max_faces: int = MAX_FACES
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
        """The config of preset ``name`` (:data:`meshgpt_model.presets.GPT`)."""
        return cls(**presets.fields("gpt", name))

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


class GPT(GenerationMixin, HierarchicalMixin, nn.Module):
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
        attn_mask = attention_mask(past, t, key_valid, idx.device)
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
            tokens: ``(B, T)`` int64 inputs, ``[START, s_0, ...]`` (:func:`~meshgpt_model.nn.sequences.training_example`) or a
                window of them; ``-1`` = padding. ``T <= context_length``.
            targets: ``(B, T)`` int64, the token each position predicts, ``-1`` = ignore.
            start_position: absolute position of column 0, an int or ``(B,)`` per sample (a
                window's ``start``, see :func:`~meshgpt_model.nn.sequences.training_windows`).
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
    # Checkpoints
    # ---------------------------------------------------------------------------------------

    def checkpoint_meta(self) -> dict:
        """The ``config.json`` contents: format, version and config."""
        return checkpoint_meta(CHECKPOINT_FORMAT, CHECKPOINT_VERSION, self.config.to_dict())

    def save(self, directory: str | Path) -> Path:
        """Write ``model.safetensors`` (weights and the code table) and ``config.json``."""
        return save_model_dir(self, directory, self.checkpoint_meta())

    @classmethod
    def load(cls, directory: str | Path, device: str | torch.device = "cpu", dtype: torch.dtype | None = None) -> GPT:
        """Rebuild a model from :meth:`save`'s directory, in eval mode, on ``device``; ``dtype``
        (``torch.bfloat16`` for sampling) casts its weights as they are read. Built on the meta
        device and filled one tensor at a time: loading holds one copy of the weights."""
        config = read_model_config(directory, CHECKPOINT_FORMAT, CHECKPOINT_VERSION)
        with torch.device("meta"):
            model = cls(GPTConfig.from_dict(config))
        load_state(model, Path(directory) / WEIGHTS_FILE, dtype=dtype)
        return model.to(device).eval()
