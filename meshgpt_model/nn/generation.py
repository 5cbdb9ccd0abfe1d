"""Sampling and beam search over MeshGPT's transformer (:class:`GenerationMixin`, a base of
:class:`~meshgpt_model.nn.gpt.GPT`).

Sequence rules (:meth:`GenerationMixin.constrain_logits`): END may only be chosen at a face
boundary (``p % D == 0``); at the last face the context or ``max_faces`` allows
(:attr:`~meshgpt_model.nn.gpt.GPTConfig.max_generated_faces`) END is the only choice. With
``distinct_faces``, no face repeats an earlier one (:mod:`meshgpt_model.nn.face_rules`).
:func:`~meshgpt_model.nn.sequences.sequence_faces` turns a generated sequence into faces.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .face_rules import ban_repeated_faces, ruled_positions
from .sequences import IGNORE


class GenerationMixin:
    """``generate`` and ``beam_search`` for a model with ``config`` (a
    :class:`~meshgpt_model.nn.gpt.GPTConfig`), ``lm_head``, ``new_cache`` and ``_run`` (logits of
    columns at absolute positions, extending a cache)."""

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
        END (``config.end_token``) when the model stopped. :func:`~meshgpt_model.nn.sequences.sequence_faces` turns one into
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
