"""A sampling rule over whole faces: a face's tokens never repeat an earlier face's.

A triangle mesh never holds one face twice, and a training sequence never does (the dataset's
faces are distinct), yet a sampled sequence can: the GPT names the three vertices of a face it
already wrote, and the mesh fails the validity check with a duplicate face. The rule removes
that choice at the last token of every face: each token that would complete the same three
vertex tokens as an earlier face (in any order, so either winding) gets probability zero, and
the rest of the distribution is renormalised by the sampler, as the END rule of
:meth:`~meshgpt_model.nn.gpt.GPT.constrain_logits` is. A face is ``tokens_per_face`` tokens,
three corners of ``tokens_per_face // 3`` each (a code tuple, or the corner's three coordinate
bins), so the rule reads the same for learned tokens and for coordinates.

It is a rule on token sequences: two faces over distinct code tuples that the autoencoder
decodes onto the same three positions are not seen by it.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
import torch

#: The six orders of a face's three corners: a face equals another in any of them.
CORNER_ORDERS = tuple(itertools.permutations(range(3)))


def ruled_positions(positions, tokens_per_face: int, near: int = 0):
    """Whether the token at each position (an int, or a tensor of them) is one the rule can ban:
    the third corner's last ``near + 1`` tokens (:func:`repeated_face_tokens` bans nothing
    elsewhere, and skipping the other positions keeps sampling from reading the sequence there)."""
    return positions % tokens_per_face >= tokens_per_face - 1 - near


def repeated_face_tokens(sequence: Sequence[int], tokens_per_face: int, near: int = 0) -> list[int]:
    """The tokens that, appended to ``sequence``, would make its open face repeat an earlier face
    (the same corners, in any order).

    ``sequence`` holds whole faces, then the open face's tokens so far. With ``near`` 0 a repeat
    is exact, and only the last token of a face can complete one. With ``near`` N > 0 a face
    also repeats an earlier one when its first two corners are that face's (in some order) and
    its third corner agrees with that face's on every token but the last N: at each of the third
    corner's last N + 1 tokens, the token that would keep it agreeing is banned, so the third
    corner leaves the earlier face's a token sooner. For learned tokens (a corner is its residual
    levels, coarse to fine) ``near`` 1 keeps a face from naming an earlier face's third vertex
    with another finest code, which decodes onto the same position. ``near`` must leave the
    third corner at least its first token (``near < tokens_per_face // 3``).
    """
    if tokens_per_face % 3:
        raise ValueError(f"a face is three corners: tokens_per_face must be a multiple of 3, not {tokens_per_face}")
    per_corner = tokens_per_face // 3
    if not 0 <= near < per_corner:
        raise ValueError(f"near must lie in 0..{per_corner - 1} (a corner is {per_corner} tokens), not {near}")
    n = len(sequence)
    p = n % tokens_per_face  # the open face's tokens so far; the next token is its p-th
    if p < tokens_per_face - 1 - near or n < tokens_per_face:
        return []
    seq = np.asarray(sequence, dtype=np.int64)
    faces = seq[: n - p].reshape(-1, 3, per_corner)  # (F, 3, C) the whole faces
    open_face = seq[n - p:]  # two corners and the first tokens of the third
    banned: set[int] = set()
    for order in CORNER_ORDERS:
        flat = faces[:, order].reshape(len(faces), tokens_per_face)  # (F, 3C) the faces in this order
        match = (flat[:, :p] == open_face).all(axis=1)
        banned.update(flat[match, p].tolist())
    return sorted(banned)


def ban_repeated_faces(logits: torch.Tensor, sequences: Sequence[Sequence[int]], tokens_per_face: int,
                       rows: Sequence[int] | None = None, near: int = 0) -> torch.Tensor:
    """``logits (B, V)`` for the next token of each of ``sequences`` (B of them, prefixes
    included), with the tokens that would repeat an earlier face set to ``-inf``
    (:func:`repeated_face_tokens` with ``near``). A row whose every finite logit would be banned is left as it
    is: the rule never leaves a row without a choice. ``rows``: only these rows (None: all).
    Returns ``logits`` itself when nothing is banned, else a masked copy."""
    out = logits
    for b in range(len(sequences)) if rows is None else rows:
        banned = repeated_face_tokens(sequences[b], tokens_per_face, near)
        if not banned:
            continue
        row = out[b].clone()
        row[banned] = float("-inf")
        if not torch.isfinite(row).any():
            continue
        if out is logits:
            out = logits.clone()
        out[b] = row
    return out
