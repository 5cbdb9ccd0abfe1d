"""When generation ends: beam search's END rule against toy models whose next-token
distributions are known exactly, and the sampling defaults of ``sample``.

A toy GPT here ignores its inputs and returns logits that depend only on the position (and so on
the face count), so the length distribution of ancestral sampling is known in closed form and
beam search's choice can be checked against it.
"""

import math

import pytest
import torch

from meshgpt_model.nn.gpt import GPT, GPTConfig

#: 4 values + END, D = 2 tokens per face, at most 12 faces.
TOY = GPTConfig(vocab_size=5, codes_per_face=2, code_dim=4, max_faces=12, context_length=2 * 12 + 1,
                n_layer=1, n_head=1, n_embd=8)
END = TOY.end_token


class PositionalToy(GPT):
    """A GPT whose logits depend on the predicted position only.

    At a face boundary after ``k >= 1`` faces: END with probability ``end_probability(k)``, the
    rest split 0.6 / 0.4 between values 0 and 1 (each face starts with 0 or 1; no ties, so every
    search has one answer); the first face starts with 0 (0.6) or 1 (0.4). Inside a face: value 2
    with 0.9, value 3 with 0.1.
    """

    def __init__(self, end_probability):
        torch.manual_seed(0)
        super().__init__(TOY, torch.zeros(TOY.num_values, TOY.code_dim))
        self.end_probability = end_probability

    def probabilities(self, position: int) -> torch.Tensor:
        p = torch.zeros(TOY.vocab_size)
        d = TOY.tokens_per_face
        if position % d:
            p[2], p[3] = 0.9, 0.1
        elif position == 0:
            p[0], p[1] = 0.6, 0.4
        else:
            e = self.end_probability(position // d)
            p[END], p[0], p[1] = e, 0.6 * (1 - e), 0.4 * (1 - e)
        return p

    def _run(self, idx, positions, cache=None, key_valid=None, head=True):
        if cache is not None:
            cache.advance(idx.shape[1])
        logp = torch.stack([self.probabilities(int(p)).log() for p in positions.reshape(-1)])
        return logp.reshape(*positions.shape, TOY.vocab_size)


def faces_of(tokens: list[int]) -> int:
    assert tokens[-1] == END and (len(tokens) - 1) % TOY.tokens_per_face == 0
    return (len(tokens) - 1) // TOY.tokens_per_face


def test_the_default_end_rule_does_not_return_the_first_likely_end():
    # END has probability 0.2 at every face boundary, the likeliest next-face token 0.48: END is
    # likely (ancestral sampling draws 5 faces on average) but never the step's best candidate.
    toy = PositionalToy(lambda k: 0.2)
    g = torch.Generator().manual_seed(0)
    ancestral = [faces_of(s) for s in toy.generate(200, 100, temperature=1.0, generator=g)]
    assert 4.0 < sum(ancestral) / len(ancestral) < 6.0  # geometric, mean 1 / 0.2
    # The old rule ended a beam on any END among the step's top candidates and then ranked by
    # total log-probability: every beam sequence returned 1 face.
    (plain, _), = toy.beam_search(6, 100)
    assert faces_of(plain) > 1
    # Beam sampling (the Gumbel-noise option) likewise no longer returns 1 face every time.
    g = torch.Generator().manual_seed(0)
    sampled = [faces_of(toy.beam_search(6, 100, temperature=1.0, generator=g)[0][0]) for _ in range(10)]
    assert sum(f == 1 for f in sampled) <= 2
    # Length-normalised scoring (a = 1: mean log-probability per token) is offered; a = 0 is the
    # plain likeliest sequence, which is the 1-face mesh here.
    (likeliest, score), = toy.beam_search(6, 100, length_penalty=0.0)
    assert faces_of(likeliest) == 1
    assert score == pytest.approx(math.log(0.6 * 0.9 * 0.2), abs=1e-5)


def test_the_default_end_rule_ends_where_end_becomes_the_likeliest_token():
    # A model that has learnt a length: END is unlikely before face 5 and the likeliest token at
    # face 5. The authors' rule ends there; the old rule ended after 1 face.
    toy = PositionalToy(lambda k: 0.1 if k < 5 else 0.7)
    (tokens, score), = toy.beam_search(6, 100)
    assert faces_of(tokens) == 5
    assert tokens == [0, 2, 0, 2, 0, 2, 0, 2, 0, 2, END]  # the likeliest faces
    assert score == pytest.approx(math.log(0.6 * 0.9 * (0.54 * 0.9) ** 4 * 0.7), abs=1e-4)
    # Width 1 under the default rule is greedy decoding.
    assert toy.beam_search(1, 100)[0][0] == toy.generate(1, 100, temperature=0)[0]
    # More than one sequence: each ends by the rule, the likeliest first.
    beams = toy.beam_search(6, 100, num_return=3)
    assert len(beams) == 3 and all(faces_of(t) == 5 for t, _ in beams)
    assert [s for _, s in beams] == sorted((s for _, s in beams), reverse=True)


def test_length_normalised_scoring_ranks_by_mean_log_probability():
    toy = PositionalToy(lambda k: 0.1 if k < 5 else 0.7)
    (tokens, score), = toy.beam_search(6, 100, length_penalty=1.0)
    # Per token: stopping at face 5 costs log 0.7 once; going on costs log 0.54 + log 0.9 per
    # face, and stopping earlier costs log 0.1. Face 5 has the best mean.
    assert faces_of(tokens) == 5
    with pytest.raises(ValueError, match="length_penalty"):
        toy.beam_search(2, 10, length_penalty=-1.0)


def test_out_of_tokens_returns_the_best_backup_then_unfinished_beams():
    toy = PositionalToy(lambda k: 0.2)
    # 3 faces of 2 tokens = 6 tokens: END was a candidate (a backup) but never the best.
    beams = toy.beam_search(3, 6, num_return=3)
    assert beams[0][0][-1] == END and faces_of(beams[0][0]) in (1, 2)
    assert any(t[-1] != END for t, _ in beams)  # the rest is unfinished beams
