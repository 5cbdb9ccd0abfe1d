"""The distinct-faces sampling rule: no sampled face repeats an earlier face's vertex tokens."""

from __future__ import annotations

import json

import pytest
import torch

from meshgpt_model.nn.face_rules import ban_repeated_faces, repeated_face_tokens
from meshgpt_model.nn.gpt import GPT, GPTConfig
from meshgpt_model.nn.sequences import sequence_faces

CODES = GPTConfig(vocab_size=33, codes_per_face=6, code_dim=8, max_faces=12, context_length=64,
                  n_layer=1, n_head=2, n_embd=16)
COORDS = GPTConfig(max_faces=12, context_length=64, n_layer=1, n_head=2, n_embd=16).with_coordinates(levels=16)
BOTH = pytest.mark.parametrize("config", [CODES, COORDS], ids=["codes", "coordinates"])


def test_the_last_token_of_a_face_equal_to_an_earlier_one_is_banned_in_any_corner_order():
    # two tokens per corner: face (A, B, C) with A = (1, 2), B = (3, 4), C = (5, 6)
    face = [1, 2, 3, 4, 5, 6]
    assert repeated_face_tokens(face + [1, 2, 3, 4, 5], 6) == [6]  # the same order
    assert repeated_face_tokens(face + [5, 6, 1, 2, 3], 6) == [4]  # rotated
    assert repeated_face_tokens(face + [3, 4, 1, 2, 5], 6) == [6]  # the other winding
    assert repeated_face_tokens(face + [1, 2, 3, 4, 7], 6) == []  # no earlier face starts so
    assert repeated_face_tokens(face + [1, 2, 3, 4], 6) == []  # not the last token of a face
    assert repeated_face_tokens([1, 2, 3, 4, 5], 6) == []  # no earlier face at all
    # two earlier faces that differ in their last token only: both are banned
    assert repeated_face_tokens(face + [1, 2, 3, 4, 5, 9] + [1, 2, 3, 4, 5], 6) == [6, 9]
    with pytest.raises(ValueError, match="multiple of 3"):
        repeated_face_tokens(face, 4)


def test_near_repeats_ban_a_third_vertex_that_differs_only_in_its_last_tokens():
    face = [1, 2, 3, 4, 5, 6, 7, 8, 9]  # three tokens per corner: residual levels, coarse to fine
    assert repeated_face_tokens(face + [1, 2, 3, 4, 5, 6, 7], 9, near=1) == [8]  # keep 7, 8 and only 9 differs
    assert repeated_face_tokens(face + [1, 2, 3, 4, 5, 6, 7], 9, near=0) == []
    assert repeated_face_tokens(face + [4, 5, 6, 1, 2, 3, 7], 9, near=1) == [8]  # the other winding
    assert repeated_face_tokens(face + [1, 2, 3, 4, 5, 6, 7, 0], 9, near=1) == []  # already left it
    assert repeated_face_tokens(face + [1, 2, 3, 4, 5, 6, 7, 8], 9, near=1) == [9]  # the exact repeat too
    assert repeated_face_tokens(face + [1, 2, 3, 4, 5, 6], 9, near=1) == []  # the third vertex's first token is free
    assert repeated_face_tokens(face + [1, 2, 3, 4, 5, 6], 9, near=2) == [7]
    with pytest.raises(ValueError, match="near must lie in 0..2"):
        repeated_face_tokens(face, 9, near=3)


def test_the_default_near_repeats_follow_the_tokens():
    from meshgpt_model.inference.sample import default_near_repeats

    assert default_near_repeats(GPTConfig.preset("micro")) == 1  # 3 residual levels per vertex
    assert default_near_repeats(GPTConfig()) == 1  # the paper's 2
    assert default_near_repeats(COORDS) == 0


def test_a_row_whose_every_choice_repeats_a_face_keeps_its_logits():
    seqs = [[0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1]]
    logits = torch.zeros(2, 3)
    logits[:, 1:] = float("-inf")  # only token 0 is possible
    out = ban_repeated_faces(logits, seqs, 6)
    assert torch.equal(out, logits)  # row 0: 0 repeats the first face, but it is the only choice
    free = ban_repeated_faces(torch.zeros(2, 3), seqs, 6)
    assert free[0].tolist() == [float("-inf"), 0.0, 0.0] and free[1].tolist() == [0.0, 0.0, 0.0]


def repeating_model(config: GPTConfig) -> GPT:
    """A GPT whose every prediction prefers token 0, then 1, 2, ... (END last): unconstrained,
    it writes the face of zeros again and again."""
    torch.manual_seed(0)
    table = torch.randn(config.num_values, config.code_dim) if config.tokens == "codes" else None
    model = GPT(config, code_embeddings=table)
    ramp = -torch.arange(config.vocab_size, dtype=torch.float32) * 4.0
    ramp[config.end_token] = -1e3

    def run(idx, positions, cache=None, key_valid=None):
        return ramp.expand(idx.shape[0], idx.shape[1], config.vocab_size).clone()

    model._run = run
    return model


def face_sets(seq: list[int], config: GPTConfig) -> list[tuple]:
    faces, _ = sequence_faces(seq, config)
    per_corner = config.tokens_per_face // 3
    return [tuple(sorted(tuple(f[i * per_corner:(i + 1) * per_corner]) for i in range(3))) for f in faces.tolist()]


@BOTH
def test_generate_with_distinct_faces_never_repeats_a_face(config):
    model = repeating_model(config)
    free = model.generate(2, 5 * config.tokens_per_face, temperature=0)
    ruled = model.generate(2, 5 * config.tokens_per_face, temperature=0, distinct_faces=True)
    assert len(set(face_sets(free[0], config))) == 1  # the same face five times
    for seq in ruled:
        sets = face_sets(seq, config)
        assert len(sets) == 5 and len(set(sets)) == 5
    # the rule changes the last token of the second face first, nothing before it
    first = next(i for i, (a, b) in enumerate(zip(free[0], ruled[0])) if a != b)
    assert first == 2 * config.tokens_per_face - 1
    # a prefix's faces count as earlier faces
    prefix = [0] * config.tokens_per_face
    cont = model.generate(1, config.tokens_per_face, temperature=0, prefix=prefix, distinct_faces=True)[0]
    assert cont[: config.tokens_per_face] == prefix and cont[-1] != 0


def shares_two_corners_and_the_thirds_start(a: list[int], b: list[int], per_corner: int, keep: int) -> bool:
    """Whether faces ``a`` and ``b`` share two corners and third corners agree on their first ``keep`` tokens."""
    ca = [tuple(a[i * per_corner:(i + 1) * per_corner]) for i in range(3)]
    cb = [tuple(b[i * per_corner:(i + 1) * per_corner]) for i in range(3)]
    for i in range(3):
        rest_a, rest_b = [c for j, c in enumerate(ca) if j != i], None
        for k in range(3):
            rest_b = [c for j, c in enumerate(cb) if j != k]
            if sorted(rest_a) == sorted(rest_b) and ca[i][:keep] == cb[k][:keep]:
                return True
    return False


def test_generate_with_near_repeats_moves_the_third_vertex_off_an_earlier_face():
    model = repeating_model(CODES)  # two tokens per corner
    seq = model.generate(1, 5 * CODES.tokens_per_face, temperature=0, distinct_faces=True, near=1)[0]
    faces, _ = sequence_faces(seq, CODES)
    faces = faces.tolist()
    assert len(faces) == 5
    for i in range(5):
        for j in range(i):
            assert not shares_two_corners_and_the_thirds_start(faces[i], faces[j], 2, 1), (faces[i], faces[j])


@BOTH
def test_beam_search_with_distinct_faces_never_repeats_a_face(config):
    model = repeating_model(config)
    (seq, _), = model.beam_search(2, 4 * config.tokens_per_face, distinct_faces=True)
    sets = face_sets(seq, config)
    assert len(sets) == 4 and len(set(sets)) == 4
    (free, _), = model.beam_search(2, 4 * config.tokens_per_face)
    assert len(set(face_sets(free, config))) == 1


@pytest.mark.slow
def test_sample_records_the_rule_and_without_it_samples_as_before(tmp_path, tokenized):
    from typer.testing import CliRunner

    from meshgpt_model.cli import app

    runner = CliRunner()
    common = ["--preset", "tiny", "--batch-size", "2", "--device", "cpu", "--max-steps", "2"]
    gpt = tmp_path / "gpt"
    r = runner.invoke(app, ["train", "gpt", "--data", str(tokenized), "--tokens", "coordinates", "--out", str(gpt), *common])
    assert r.exit_code == 0, r.output
    manifests = {}
    for flag in ("", "--allow-repeated-faces"):
        out = tmp_path / (flag.strip("-") or "default")
        r = runner.invoke(app, ["sample", str(gpt), "--out", str(out), "--num", "3", "--max-faces", "10",
                                "--device", "cpu", "--temperature", "1", *([flag] if flag else []), "--no-progress"])
        assert r.exit_code == 0, r.output
        manifests[flag] = [json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()]
    assert [(m["distinct_faces"], m["near_repeats"]) for m in manifests[""]] == [(True, 0)] * 3  # coordinates: exact
    assert [(m["distinct_faces"], m["near_repeats"]) for m in manifests["--allow-repeated-faces"]] == [(False, 0)] * 3
    r = runner.invoke(app, ["sample", str(gpt), "--out", str(tmp_path / "bad"), "--near-repeats", "3", "--device", "cpu"])
    assert r.exit_code != 0 and "0..2" in r.output
    r = runner.invoke(app, ["sample", str(gpt), "--out", str(tmp_path / "bad2"), "--near-repeats", "1",
                            "--allow-repeated-faces", "--device", "cpu"])
    assert r.exit_code != 0 and "does nothing" in r.output


def test_the_repeat_analysis_counts_pairs_by_shared_levels_and_by_position():
    import sys
    from pathlib import Path

    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    from micro_repeats import near_pairs, position_repeats

    a = [[1, 1, 1], [2, 2, 2], [3, 3, 3]]
    b = [[2, 2, 2], [1, 1, 1], [3, 3, 9]]  # two shared tuples, the third differs in its finest code
    c = [[1, 1, 1], [2, 2, 2], [4, 3, 3]]  # the third differs in its coarsest code
    codes = np.array([a, b, c])
    assert [near_pairs(codes, d) for d in range(3)] == [3, 1, 1]  # (a, b) at every depth; (a, c), (b, c) at 0 only
    # b decodes onto a's three positions: one pair, one corner differing in the finest level only
    bins = np.array([[0, 0, 0, 5, 5, 5, 9, 9, 9], [5, 5, 5, 0, 0, 0, 9, 9, 9], [0, 0, 0, 5, 5, 5, 7, 7, 7]])
    r = position_repeats(codes, bins)
    assert r["gaps"] == [1] and r["counts"]["pairs"] == 1
    assert r["counts"]["corners_same_tuple"] == 2 and r["counts"]["corners_differing_in_levels_001"] == 1
    assert r["counts"]["pairs_same_tuples"] == 0
