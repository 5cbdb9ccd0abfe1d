"""The hierarchical layout of MeshGPT's transformer (``GPTConfig.fine_layers`` > 0; not in the
paper, the layout of meshgpt-pytorch's ``MeshTransformer``): the trunk's blocks run over one
token per face, the fine blocks over each face's tokens. :class:`HierarchicalMixin` is a base of
:class:`~meshgpt_model.nn.gpt.GPT`, whose ``_run`` calls it when the config asks for it."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .caches import FaceCache, attention_mask


class HierarchicalMixin:
    """The hierarchical forward passes, over the modules :class:`~meshgpt_model.nn.gpt.GPT`
    builds for it (``face_proj``, ``ln_trunk``, ``fine_blocks``) and its embeddings."""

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
        mask = attention_mask(0, n_faces, key_valid, idx.device)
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
            mask = attention_mask(cache.trunk.length, 1, key_valid, idx.device)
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
