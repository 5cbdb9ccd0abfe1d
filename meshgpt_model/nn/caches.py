"""Incremental-decoding state of MeshGPT's transformer: the flat GPT's keys and values
(:class:`KVCache`), the hierarchical GPT's face-level state (:class:`FaceCache`), and the
attention mask of new columns after cached ones (:func:`attention_mask`)."""

from __future__ import annotations

import torch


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


def attention_mask(past: int, t: int, key_valid: torch.Tensor | None, device) -> torch.Tensor | None:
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
