"""MeshGPT's transformer (meshgpt_model.nn.gpt) at toy sizes on the CPU.

What is checked: the sequence layout and the loss's padding rule; the frozen code table (no
gradient, saved, loaded); the generation rules (END only at face boundaries, forced END at the
face limit) on a model rigged to break them; KV cache vs full recompute, batched vs one by one;
prefixes kept and continued; absolute positions across windows and cache chunks; beam search
against brute force; a tiny model overfit on two meshes and regenerated exactly; checkpoints.
"""

import dataclasses
import itertools
import json
import math

import pytest
import torch
import torch.nn.functional as F
from safetensors import safe_open

from meshgpt_model.nn.caches import KVCache
from meshgpt_model.nn.checkpoints import CONFIG_FILE, WEIGHTS_FILE
from meshgpt_model.nn.gpt import GPT, GPTConfig
from meshgpt_model.nn.sequences import collate_examples, length_groups, sequence_faces, training_example, training_windows

#: Codes: 32 codes + END, D = 6, 10 faces fit the context (6 * 10 + 1 = 61 <= 64).
CODES = GPTConfig(
    vocab_size=33, codes_per_face=6, code_dim=8, max_faces=12, context_length=64, n_layer=2, n_head=2, n_embd=32
)
#: The coordinate baseline over 16 bins: 9 per face, 7 faces fit the context.
COORDS = GPTConfig(
    max_faces=12, context_length=64, n_layer=2, n_head=2, n_embd=32
).with_coordinates(levels=16)
BOTH = pytest.mark.parametrize("config", [CODES, COORDS], ids=["codes", "coordinates"])
#: The same as hierarchical GPTs: 2 trunk layers over faces, 1 over each face's tokens.
CODES_H, COORDS_H = CODES.with_fine_layers(1), COORDS.with_fine_layers(1)
ALL = pytest.mark.parametrize("config", [CODES, COORDS, CODES_H, COORDS_H],
                              ids=["codes", "coordinates", "codes-hier", "coordinates-hier"])


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Toy matrices gain nothing from intra-op threads, and on a busy machine OpenMP threads that
    wait for a core make these tests several times slower (measured: 5 s vs 37 s)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def make_model(config: GPTConfig, seed: int = 0) -> GPT:
    torch.manual_seed(seed)
    table = torch.randn(config.num_values, config.code_dim) if config.tokens == "codes" else None
    return GPT(config, table).eval()


def random_sequence(config: GPTConfig, faces: int, seed: int) -> list[int]:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, config.num_values, (faces * config.tokens_per_face,), generator=g).tolist()


def constrained_log_prob(model: GPT, sequences: list[list[int]]) -> torch.Tensor:
    """Total log-probability of each full sequence (ending with END) under the generation rules,
    computed in one batched forward pass: the independent check for beam search."""
    c = model.config
    examples = [training_example(s[:-1], c) for s in sequences]
    inputs, targets = collate_examples(examples)
    logits, _ = model(inputs)  # (B, T, V)
    b, t, v = logits.shape
    positions = torch.arange(t).repeat(b)
    logp = model.constrain_logits(logits.reshape(-1, v), positions).log_softmax(-1).reshape(b, t, v)
    picked = logp.gather(2, targets.clamp_min(0)[..., None])[..., 0]  # (B, T)
    return picked.masked_fill(targets < 0, 0.0).sum(1)


# -------------------------------------------------------------------------------------------------
# Config and sequence layout
# -------------------------------------------------------------------------------------------------


def test_presets_and_config_round_trip():
    paper = GPTConfig.preset("paper")
    assert (paper.n_layer, paper.n_head, paper.n_embd, paper.context_length) == (24, 16, 768, 4608)
    assert (paper.vocab_size, paper.codes_per_face, paper.code_dim) == (16385, 6, 192)
    assert paper.max_generated_faces == 767  # 6 * 767 + 1 <= 4608
    assert paper.with_coordinates().vocab_size == 129 and paper.with_coordinates().tokens_per_face == 9
    tiny = GPTConfig.preset("tiny")
    assert tiny.n_layer == 2 and tiny.n_embd <= 128 and tiny.codes_per_face == 9  # the tiny autoencoder's D
    assert tiny.max_generated_faces == 256 and tiny.context_length == 9 * 256 + 1
    for config in (paper, tiny, COORDS):
        d = json.loads(json.dumps(config.to_dict()))
        assert GPTConfig.from_dict(d) == config
    with pytest.raises(ValueError, match="unknown"):
        GPTConfig.from_dict({**CODES.to_dict(), "block_size": 3})
    with pytest.raises(ValueError, match="levels"):
        GPTConfig(tokens="coordinates", vocab_size=10)
    with pytest.raises(ValueError):
        GPTConfig.preset("huge")


def test_training_example_and_collate_layout():
    s = list(range(12))  # 2 faces of 6
    inputs, targets = training_example(torch.tensor(s).reshape(2, 6), CODES)
    assert inputs.tolist() == [CODES.start_token, *s]
    assert targets.tolist() == [*s, CODES.end_token]
    with pytest.raises(ValueError, match="whole faces"):
        training_example(s[:5], CODES)
    with pytest.raises(ValueError, match="0.."):
        training_example([CODES.end_token] * 6, CODES)
    short = training_example(s[:6], CODES)
    x, y = collate_examples([short, (inputs, targets)])
    assert x.shape == y.shape == (2, 13)
    assert (y[0, 7:] == -1).all() and (x[0, 7:] == -1).all() and y[1].tolist() == targets.tolist()
    faces, finished = sequence_faces([*s, CODES.end_token], CODES)
    assert finished and faces.tolist() == [s[:6], s[6:]]
    faces, finished = sequence_faces(s[:9], CODES)  # cut mid-face: the partial face is dropped
    assert not finished and faces.tolist() == [s[:6]]


@ALL
def test_logits_shape_and_loss_ignores_padding(config):
    model = make_model(config)
    long = training_example(random_sequence(config, 4, 1), config)
    short = training_example(random_sequence(config, 2, 2), config)
    inputs, targets = collate_examples([long, short])
    logits, loss = model(inputs, targets)
    assert logits.shape == (2, inputs.shape[1], config.vocab_size)
    keep = targets != -1
    assert torch.allclose(loss, F.cross_entropy(logits[keep], targets[keep]))
    # Padding is invisible to the real positions (causal), and the loss does not count it.
    alone, alone_loss = model(short[0][None], short[1][None])
    n = len(short[0])
    assert torch.allclose(logits[1, :n], alone[0], atol=1e-5)
    only_short = targets.clone()
    only_short[0] = -1
    assert torch.allclose(model(inputs, only_short)[1], alone_loss, atol=1e-5)
    all_ignored = torch.full_like(targets, -1)
    assert model(inputs, all_ignored)[1].item() == 0.0
    with pytest.raises(ValueError, match="context"):
        model(torch.zeros(1, config.context_length + 1, dtype=torch.long))


@ALL
def test_training_loss_without_logits_matches_the_full_output(config):
    """logits=False runs the output layer only where a target is scored: the same loss (mean and
    sum) and the same gradients as the full (B, T, V) output."""
    model = make_model(config).train()
    inputs, targets = collate_examples([training_example(random_sequence(config, f, f), config) for f in (5, 2, 3)])
    targets[0, 3] = -1  # an ignored target inside a sequence, besides the padding
    full_logits, full = model(inputs, targets)
    full.backward()
    want = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    model.zero_grad()
    no_logits, loss = model(inputs, targets, logits=False)
    loss.backward()
    assert no_logits is None and torch.allclose(loss, full, atol=1e-6)
    for n, p in model.named_parameters():
        if n in want:
            assert torch.allclose(p.grad, want[n], atol=1e-6), n
    # In chunks of 5 rows (the last one shorter), gradients from the forward pass: the same.
    model.zero_grad()
    model.LOSS_CHUNK_LOGITS = config.vocab_size * 5
    _, chunked = model(inputs, targets, logits=False)
    (2.5 * chunked).backward()  # the upstream gradient scales them
    assert torch.allclose(chunked, full, atol=1e-6)
    for n, p in model.named_parameters():
        if n in want:
            assert torch.allclose(p.grad, 2.5 * want[n], atol=1e-5), n
    with torch.no_grad():  # evaluation: plain chunks
        assert torch.allclose(model(inputs, targets, logits=False)[1], full, atol=1e-6)
    del model.LOSS_CHUNK_LOGITS
    keep = targets != -1
    summed = model(inputs, targets, logits=False, reduction="sum")[1]
    assert torch.allclose(summed, F.cross_entropy(full_logits[keep], targets[keep], reduction="sum"), rtol=1e-5)
    with pytest.raises(ValueError, match="reduction"):
        model(inputs, targets, reduction="none")
    with pytest.raises(ValueError, match="needs targets"):
        model(inputs, logits=False)


def _group_cost(lengths, group, overhead):
    t = max(lengths[i] for i in group)
    return len(group) * t * (t + overhead) + overhead * overhead


def _set_partitions(items):
    if not items:
        yield []
        return
    first, rest = items[0], items[1:]
    for part in _set_partitions(rest):
        for k in range(len(part)):
            yield part[:k] + [[first] + part[k]] + part[k + 1:]
        yield [[first]] + part


def test_length_groups_is_the_cheapest_partition():
    """Against brute force over every set partition (not only the runs of the sorted order the
    dynamic programme searches): the same minimum cost; every example exactly once; deterministic."""
    g = torch.Generator().manual_seed(0)
    for trial in range(40):
        n = 1 + trial % 7
        lengths = torch.randint(1, 300, (n,), generator=g).tolist()
        overhead = [0, 16, 64, 256, 2048][trial % 5]
        groups = length_groups(lengths, overhead)
        assert sorted(i for grp in groups for i in grp) == list(range(n))
        got = sum(_group_cost(lengths, grp, overhead) for grp in groups)
        best = min(sum(_group_cost(lengths, grp, overhead) for grp in part) for part in _set_partitions(list(range(n))))
        assert got == best, (lengths, overhead, groups)
        assert length_groups(lengths, overhead) == groups
    assert length_groups([10, 30, 20], 0) == [[1], [2], [0]]  # no call overhead: one by one, longest first
    assert length_groups([10, 300, 11], 10 ** 6) == [[1, 2, 0]]  # a huge one: one batch, longest first
    assert length_groups([], 5) == []


# -------------------------------------------------------------------------------------------------
# The frozen code table
# -------------------------------------------------------------------------------------------------


def test_code_table_is_frozen_and_saved(tmp_path):
    model = make_model(CODES).train()
    table = model.code_embeddings.clone()
    assert not model.code_embeddings.requires_grad
    assert all(p is not model.code_embeddings for p in model.parameters())
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=0.1)
    inputs, targets = collate_examples([training_example(random_sequence(CODES, 3, 0), CODES)])
    for _ in range(3):
        _, loss = model(inputs, targets)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
    assert model.code_embeddings.grad is None and torch.equal(model.code_embeddings, table)
    assert model.code_proj.weight.requires_grad
    # END's input embedding takes part in every graph (DDP needs a gradient for each parameter).
    model(inputs, targets)[1].backward()
    assert model.end_embedding.grad is not None

    model.save(tmp_path / "ckpt")
    with safe_open(str(tmp_path / "ckpt" / WEIGHTS_FILE), "pt") as f:
        assert torch.equal(f.get_tensor("code_embeddings"), table)
    loaded = GPT.load(tmp_path / "ckpt")
    assert torch.equal(loaded.code_embeddings, table)

    with pytest.raises(RuntimeError, match="never set"):
        GPT(CODES)(inputs)
    with pytest.raises(ValueError, match="must be"):
        GPT(CODES).set_code_embeddings(torch.zeros(5, CODES.code_dim))


def test_from_autoencoder_copies_the_codebook():
    from meshgpt_model.nn.autoencoder import AutoencoderConfig, MeshAutoencoder

    torch.manual_seed(0)
    autoencoder = MeshAutoencoder(AutoencoderConfig.preset("tiny"))
    model = GPT.from_autoencoder(autoencoder, GPTConfig.preset("tiny"))
    c = model.config
    assert (c.vocab_size, c.code_dim, c.codes_per_face) == (4097, 32, 9)
    assert torch.equal(model.code_embeddings, autoencoder.quantizer.codebook)
    assert model.code_embeddings.data_ptr() != autoencoder.quantizer.codebook.data_ptr()  # a copy
    # A code's input is the projection of its own codebook vector e(t) (Sec. 3.2).
    code = 17
    x = model._embed(torch.tensor([[code]]), torch.tensor([[0]]))[0, 0]
    expected = model.code_proj(autoencoder.quantizer.codebook[code]) + model.face_position.weight[0]
    assert torch.allclose(x, expected + model.slot_position.weight[0], atol=1e-6)


# -------------------------------------------------------------------------------------------------
# Generation rules, cache, prefixes
# -------------------------------------------------------------------------------------------------


def rigged_model(config: GPTConfig, end_at_boundary: float, end_inside: float = 100.0) -> GPT:
    """A model whose logits depend only on the slot: END gets ``end_inside`` at slots 1..D-1 and
    ``end_at_boundary`` at slot 0, every value gets 0. The blocks add nothing, the input is the
    slot encoding alone, and lm_head's END row is solved for the two final hidden states."""
    model = make_model(config)
    with torch.no_grad():
        for block in model.blocks:
            for proj in (block.attn.c_proj, block.mlp.c_proj):
                proj.weight.zero_()
                proj.bias.zero_()
        if config.tokens == "codes":
            model.code_proj.weight.zero_()
            model.code_proj.bias.zero_()
        else:
            model.value_embedding.weight.zero_()
        for p in (model.start_embedding, model.end_embedding, model.face_position.weight, model.slot_position.weight):
            p.zero_()
        model.slot_position.weight[0, 0] = 1.0
        model.slot_position.weight[1:, 1] = 1.0
        hidden = model.ln_f(model.slot_position.weight[:2])  # (2, C): slot 0, any other slot
        want = torch.tensor([[end_at_boundary], [end_inside]])
        end_row = (torch.linalg.pinv(hidden) @ want)[:, 0]  # minimum-norm solution
        model.lm_head.weight.zero_()
        model.lm_head.weight[config.end_token] = end_row
    return model


@BOTH
def test_end_only_at_face_boundaries(config):
    d, end = config.tokens_per_face, config.end_token
    model = rigged_model(config, end_at_boundary=-100.0)
    # Unconstrained, the model wants END in the middle of every face and never at its start.
    logits, _ = model(torch.tensor([[config.start_token, 0, 0]]))
    assert logits[0, 0].argmax() != end and logits[0, 1].argmax() == end and logits[0, 2].argmax() == end
    # So it never stops by itself: generation runs to the last face that fits and must end there.
    longest = config.max_generated_faces * d
    for temperature in (0.0, 1.0):
        g = torch.Generator().manual_seed(0)
        for seq in model.generate(3, 10_000, temperature=temperature, generator=g):
            assert len(seq) == longest + 1 and seq[-1] == end and end not in seq[:-1]

    # END likely (p = 1/2) at each boundary, certain (masked) inside faces: varied lengths,
    # every one whole faces.
    model = rigged_model(config, end_at_boundary=math.log(config.num_values))
    g = torch.Generator().manual_seed(0)
    seqs = model.generate(32, 10_000, temperature=1.0, generator=g)
    lengths = {len(s) - 1 for s in seqs}
    assert all(s[-1] == end and end not in s[:-1] for s in seqs)
    assert all(n % d == 0 for n in lengths) and len(lengths) >= 3
    # A budget that runs out mid-face returns the tokens without END.
    cut = model.generate(16, 4, generator=g)
    assert all(s == [end] or (len(s) == 4 and end not in s) for s in cut) and [end] in cut


@ALL
def test_cache_matches_full_recompute(config):
    model = make_model(config, seed=1)
    with torch.no_grad():
        model.lm_head.weight.mul_(30)  # sharper distributions than an untrained model's
    d = config.tokens_per_face
    prefix = [[], random_sequence(config, 1, 5), random_sequence(config, 2, 6)]  # left padding too
    kwargs = {"batch_size": 3, "max_new_tokens": 5 * d, "prefix": prefix}
    greedy = model.generate(temperature=0, use_cache=True, **kwargs)
    assert greedy == model.generate(temperature=0, use_cache=False, **kwargs)
    sampled = []
    for use_cache in (True, False):
        g = torch.Generator().manual_seed(7)
        sampled.append(model.generate(temperature=1.0, use_cache=use_cache, generator=g, **kwargs))
    assert sampled[0] == sampled[1]
    g = torch.Generator().manual_seed(7)
    assert model.generate(temperature=1.0, generator=g, **kwargs) == sampled[0]  # reproducible
    assert sampled[0] != greedy
    # Batched (left-padded) generation equals generating each sample alone.
    for p, seq in zip(prefix, greedy):
        assert model.generate(1, 5 * d, temperature=0, prefix=[p])[0] == seq
    # top_k=1 and a tiny top_p are greedy.
    assert model.generate(temperature=1.0, top_k=1, **kwargs) == greedy
    assert model.generate(temperature=1.0, top_p=1e-6, **kwargs) == greedy


@ALL
def test_prefix_is_kept_and_continued(config):
    model = make_model(config, seed=2)
    d = config.tokens_per_face
    shared = random_sequence(config, 2, 3)
    for seq in model.generate(4, 3 * d, prefix=shared, generator=torch.Generator().manual_seed(0)):
        assert seq[: 2 * d] == shared and len(seq) > 2 * d
        assert config.end_token not in seq[: -1]
    per_sample = [random_sequence(config, 1, 4), random_sequence(config, 3, 5)]
    out = model.generate(2, 2 * d, temperature=0, prefix=[torch.tensor(p) for p in per_sample])
    for p, seq in zip(per_sample, out):
        assert seq[: len(p)] == p and len(seq) > len(p)
    with pytest.raises(ValueError, match="whole faces"):
        model.generate(1, 5, prefix=[0] * (d + 1))
    with pytest.raises(ValueError, match="END"):
        model.generate(1, 5, prefix=[config.end_token] * d)
    with pytest.raises(ValueError, match="prefixes for a batch"):
        model.generate(3, 5, prefix=per_sample)


# -------------------------------------------------------------------------------------------------
# Windows and absolute positions
# -------------------------------------------------------------------------------------------------


def test_training_windows_cover_every_target():
    assert training_windows(40, 64, 30) == [(0, 40)]
    for length, context, stride in [(100, 64, 30), (4801, 4608, 600), (61, 10, 6), (20, 10, 10)]:
        windows = training_windows(length, context, stride)
        assert all(b - a == context for a, b in windows)
        assert windows[0][0] == 0 and windows[-1][1] == length
        covered = set().union(*(range(a, b) for a, b in windows))
        assert covered == set(range(length))
        assert all(b2 > a2 >= a1 for (a1, _), (a2, b2) in itertools.pairwise(windows))
    with pytest.raises(ValueError, match="skip"):
        training_windows(100, 10, 11)


@BOTH
def test_windows_keep_absolute_positions(config):
    model = make_model(config, seed=3)
    inputs, _ = training_example(random_sequence(config, 5, 9), config)
    inputs = inputs[None]  # (1, L)
    full, _ = model(inputs)
    # A window starting at 0 is the full sequence's prefix (causal).
    assert torch.allclose(model(inputs[:, :20])[0], full[:, :20], atol=1e-5)
    # The same sequence fed in two chunks, the second at start_position=k with the first in the
    # KV cache, gives the full logits: positions are absolute, not counted from the chunk.
    k = 2 * config.tokens_per_face + 3  # mid-face
    cache = KVCache(config.n_layer, inputs.shape[1])
    first, _ = model(inputs[:, :k], cache=cache)
    second, _ = model(inputs[:, k:], start_position=k, cache=cache)
    assert torch.allclose(torch.cat([first, second], 1), full, atol=1e-5)
    # Per-sample offsets in one batch equal each window alone, and the offset matters.
    w1, w2 = inputs[:, 4:20], inputs[:, 13:29]
    batched, _ = model(torch.cat([w1, w2]), start_position=torch.tensor([4, 13]))
    assert torch.allclose(batched[0], model(w1, start_position=4)[0][0], atol=1e-5)
    assert torch.allclose(batched[1], model(w2, start_position=13)[0][0], atol=1e-5)
    assert not torch.allclose(batched[0], model(w1)[0][0], atol=1e-3)


@pytest.mark.parametrize("config", [CODES_H, COORDS_H], ids=["codes", "coordinates"])
def test_hierarchical_gpt_is_causal_runs_faces_and_steps_like_the_full_pass(config):
    """The hierarchical GPT: its trunk sees one column per face, every logit depends on the
    earlier columns only (and does depend on them, across faces through the trunk and inside a
    face through the fine blocks), and the cache's one-column steps give the full pass's logits."""
    model = make_model(config, seed=8)
    d = config.tokens_per_face
    inputs, _ = training_example(random_sequence(config, 4, 1), config)
    inputs = inputs[None]  # (1, 4D + 1)
    seen = []
    hook = model.blocks[0].register_forward_pre_hook(lambda m, a: seen.append(tuple(a[0].shape)))
    full, _ = model(inputs)  # (1, T, V)
    hook.remove()
    assert seen == [(1, 5, config.n_embd)]  # START + 4 faces, not 4D + 1 columns
    for j in (1, d, d + 2, 3 * d):  # a slot inside a face, a face's last token, ...
        changed = inputs.clone()
        changed[0, j] = (changed[0, j] + 1) % config.num_values
        out, _ = model(changed)
        assert torch.allclose(out[:, :j], full[:, :j], atol=1e-6), j  # causal
        assert not torch.allclose(out[:, j:], full[:, j:], atol=1e-4), j  # and it is read
    # Column j = kD (slot 0) reads all of face k-1 through the trunk: changing face k-1's first
    # token moves the logits from slot 0 of face k on, not the same face's earlier columns.
    changed = inputs.clone()
    changed[0, d + 1] = (changed[0, d + 1] + 1) % config.num_values
    out, _ = model(changed)
    assert torch.allclose(out[:, : d + 1], full[:, : d + 1], atol=1e-6)
    # The cache: a prefix fill, then one column at a time, across face boundaries.
    for k in (1, d + 2, 2 * d + 1):
        cache = model.new_cache(inputs.shape[1])
        parts = [model(inputs[:, :k], cache=cache)[0]]
        for j in range(k, inputs.shape[1]):
            parts.append(model(inputs[:, j : j + 1], start_position=j, cache=cache)[0])
        assert torch.allclose(torch.cat(parts, 1), full, atol=1e-5), k
    # Whole sequences only: a window that starts after START is refused, and so is a context
    # that could not hold the longest sequence.
    with pytest.raises(ValueError, match="whole sequences"):
        model(inputs[:, d:], start_position=d)
    with pytest.raises(ValueError, match="whole sequences"):
        GPTConfig.from_dict({**config.to_dict(), "context_length": 32})
    assert model.flops_per_token() < make_model(dataclasses.replace(config, fine_layers=0)).flops_per_token()


# -------------------------------------------------------------------------------------------------
# Beam search
# -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fine_layers", [0, 1], ids=["flat", "hierarchical"])
def test_beam_search_finds_the_likeliest_sequences(fine_layers):
    # 3 codes, D = 2, at most 2 faces: 1 + 9 + 81 sequences, few enough to score them all.
    config = GPTConfig(vocab_size=4, codes_per_face=2, code_dim=4, max_faces=2, context_length=5,
                       n_layer=1, n_head=2, n_embd=16).with_fine_layers(fine_layers)
    model = make_model(config, seed=4)
    with torch.no_grad():  # peaked distributions that depend strongly on the history
        model.lm_head.weight.mul_(40)
        model.blocks[0].attn.c_proj.weight.mul_(30)
        for block in getattr(model, "fine_blocks", []):
            block.attn.c_proj.weight.mul_(30)
    end = config.end_token
    every = [[end]] + [list(s) + [end] for n in (1, 2) for s in itertools.product(range(3), repeat=2 * n)]
    scores = constrained_log_prob(model, every)
    assert torch.allclose(scores.exp().sum(), torch.tensor(1.0), atol=1e-4)  # a distribution
    ranked = scores.argsort(descending=True)[:20].tolist()
    # length_penalty 0 ranks finished sequences by total log-probability: a wide enough beam is
    # the exhaustive search.
    beams = model.beam_search(width=81, max_new_tokens=10, num_return=20, length_penalty=0.0)
    assert [b for b, _ in beams] == [every[i] for i in ranked]
    assert torch.allclose(torch.tensor([s for _, s in beams]), scores[ranked], atol=1e-4)
    # Width 1 under the default end rule (END ends a beam when it is the step's best candidate)
    # is greedy decoding, scored as the full forward pass scores it.
    greedy = model.generate(1, 10, temperature=0)[0]
    (narrow, narrow_score), = model.beam_search(width=1, max_new_tokens=10)
    assert narrow == greedy and narrow[-1] == end
    assert narrow_score == pytest.approx(constrained_log_prob(model, [greedy]).item(), abs=1e-4)
    # A prefix is kept.
    assert all(b[:2] == [2, 1] for b, _ in model.beam_search(width=4, max_new_tokens=10, prefix=[2, 1], num_return=3))


# -------------------------------------------------------------------------------------------------
# Learning, checkpoints
# -------------------------------------------------------------------------------------------------


@ALL
def test_overfit_two_meshes_and_regenerate(config):
    config = GPTConfig.from_dict({**config.to_dict(), "n_embd": 64})
    model = make_model(config, seed=5).train()
    d = config.tokens_per_face
    a, b = random_sequence(config, 3, 10), random_sequence(config, 3, 11)
    b[0] = (a[0] + 1) % config.num_values  # they differ from the first token on
    inputs, targets = collate_examples([training_example(a, config), training_example(b, config)])
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for _ in range(150):
        _, loss = model(inputs, targets)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    # The first token is a coin flip between the two meshes (ln 2 over T targets); the rest is learnt.
    assert loss.item() < math.log(2) / targets.shape[1] + 0.02
    end = config.end_token
    greedy = model.generate(1, 10 * d, temperature=0)[0]
    assert greedy in (a + [end], b + [end])
    # Shape completion: the first face of either mesh is continued into that mesh.
    assert model.generate(2, 10 * d, temperature=0, prefix=[a[:d], b[:d]]) == [a + [end], b + [end]]
    assert model.beam_search(width=3, max_new_tokens=10 * d, prefix=b[:d])[0][0] == b + [end]


@ALL
def test_save_load_round_trip(config, tmp_path):
    model = make_model(config, seed=6)
    model.save(tmp_path / "ckpt")
    meta = json.loads((tmp_path / "ckpt" / CONFIG_FILE).read_text())
    assert meta["format"] == "meshgpt-gpt" and meta["version"] == 1 and meta == model.checkpoint_meta()
    loaded = GPT.load(tmp_path / "ckpt")
    assert loaded.config == config and not loaded.training
    inputs, _ = training_example(random_sequence(config, 3, 0), config)
    assert torch.equal(loaded(inputs[None])[0], model(inputs[None])[0])
    assert loaded.generate(2, 20, temperature=0) == model.generate(2, 20, temperature=0)
    # bf16 weights (sampling): the fp32 values rounded by Tensor.to, every one, buffers included
    half = GPT.load(tmp_path / "ckpt", dtype=torch.bfloat16)
    want = {k: v.to(torch.bfloat16) if v.is_floating_point() else v for k, v in model.state_dict().items()}
    got = half.state_dict()
    assert got.keys() == want.keys() and all(got[k].dtype == want[k].dtype and torch.equal(got[k], want[k]) for k in want)
    seqs = half.generate(2, 20, temperature=1.0, generator=torch.Generator().manual_seed(0))
    assert all(0 < len(q) <= 20 for q in seqs)

    for key, value in (("format", "meshgpt-autoencoder"), ("version", 2)):
        (tmp_path / "ckpt" / CONFIG_FILE).write_text(json.dumps({**meta, key: value}))
        with pytest.raises(ValueError, match=key if key == "version" else "not a meshgpt-gpt"):
            GPT.load(tmp_path / "ckpt")


def test_load_state_refuses_a_file_that_does_not_match(tmp_path):
    """The meta-device loader (GPT.load, MeshGPTRun.load) is strict: a file without one of the
    model's tensors, or with one the model lacks, is an error naming it, not a half-built model."""
    from safetensors.torch import save_file

    from meshgpt_model.nn.weights import load_state

    model = make_model(CODES, seed=1)
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    save_file({k: v for k, v in state.items() if k != "lm_head.weight"}, str(tmp_path / "short.safetensors"))
    save_file({**state, "extra.weight": torch.zeros(2)}, str(tmp_path / "long.safetensors"))
    for name, message in (("short", "lacks 1 .*lm_head.weight"), ("long", "does not have: .*extra.weight")):
        with torch.device("meta"):
            empty = GPT(CODES)
        with pytest.raises(RuntimeError, match=message):
            load_state(empty, tmp_path / f"{name}.safetensors")
    whole = (tmp_path / "long.safetensors").read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(whole[: len(whole) - 5])
    (tmp_path / "text.safetensors").write_bytes(b"not a checkpoint at all")
    for name, message in (("cut", "cut short: tensor "), ("text", "not a safetensors file")):
        with torch.device("meta"):
            empty = GPT(CODES)
        with pytest.raises(ValueError, match=message):
            load_state(empty, tmp_path / f"{name}.safetensors")


def test_read_tensors_matches_safetensors_and_casts_in_chunks(tmp_path, monkeypatch):
    """The plain-read loader gives safetensors' own reading of the file, every dtype we store,
    and a cast read in chunks (here 100 bytes, so most tensors take many) equals Tensor.to."""
    from safetensors.torch import load_file, save_file

    from meshgpt_model.nn import weights

    state = {"w": torch.randn(37, 11), "i": torch.arange(5), "b": torch.tensor([True, False]),
             "s": torch.tensor(2.5), "e": torch.zeros(0, 3)}
    save_file(state, str(tmp_path / "t.safetensors"))
    reference = load_file(str(tmp_path / "t.safetensors"))
    plain = dict(weights.read_tensors(tmp_path / "t.safetensors"))
    assert plain.keys() == reference.keys()
    assert all(plain[k].dtype == reference[k].dtype and torch.equal(plain[k], reference[k]) for k in reference)
    monkeypatch.setattr(weights, "CHUNK_BYTES", 100)
    half = dict(weights.read_tensors(tmp_path / "t.safetensors", lambda name, dtype: torch.bfloat16 if dtype.is_floating_point else None))
    for k, v in reference.items():
        want = v.to(torch.bfloat16) if v.is_floating_point() else v
        assert half[k].dtype == want.dtype and half[k].shape == want.shape and torch.equal(half[k], want), k


def test_code_inputs_codebook_learned_and_both():
    """``code_inputs``: the projected frozen embedding (the paper's), a learned row per code (its
    "w/o Encoder Features" ablation), or their sum; a config saved before the field reads as the
    paper's."""
    inputs, _ = collate_examples([training_example(random_sequence(CODES, 3, 0), CODES)])
    base = make_model(CODES)
    assert not hasattr(base, "code_value_embedding")
    both = make_model(dataclasses.replace(CODES, code_inputs="both"))
    learned = make_model(dataclasses.replace(CODES, code_inputs="learned"))
    assert not hasattr(learned, "code_proj") and hasattr(both, "code_proj")
    c = both.config
    index = inputs.clamp(0, c.num_values - 1)
    special = (inputs == c.start_token) | (inputs == c.end_token) | (inputs < 0)
    expected = both.code_proj(both.code_embeddings[index]) + both.code_value_embedding(index)
    got = both._token_embed(inputs)
    assert torch.allclose(got[~special], expected[~special])
    # the learned rows change what the model reads: same table, different logits
    assert not torch.allclose(base(inputs)[0], both(inputs)[0])
    # the learned-only model needs no code table
    assert GPT(learned.config)(inputs)[0].shape[-1] == c.vocab_size
    legacy = {k: v for k, v in CODES.to_dict().items() if k != "code_inputs"}
    assert GPTConfig.from_dict(legacy).code_inputs == "codebook"
    with pytest.raises(ValueError, match="code_inputs"):
        dataclasses.replace(CODES, code_inputs="mixed")
    assert GPTConfig.preset("micro").code_inputs == "both"
    assert GPTConfig.preset("micro").with_coordinates(32).code_inputs == "codebook"


@pytest.mark.parametrize("config", [CODES, CODES_H], ids=["flat", "hierarchical"])
def test_activation_checkpointing_gives_the_same_loss_and_gradients(config):
    """Recomputing the blocks in the backward pass changes memory, not arithmetic: with dropout
    on (its random draws replayed), the loss and every gradient match the stored-activation run."""
    config = dataclasses.replace(config, dropout=0.1)
    inputs, targets = collate_examples([training_example(random_sequence(config, 4, s), config) for s in (0, 1)])
    results = []
    for checkpointing in (False, True):
        model = make_model(config).train()
        model.activation_checkpointing = checkpointing
        torch.manual_seed(5)
        _, loss = model(inputs, targets, logits=False)
        loss.backward()
        results.append((loss.detach(), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}))
    (loss_a, grads_a), (loss_b, grads_b) = results
    assert torch.equal(loss_a, loss_b)
    assert grads_a.keys() == grads_b.keys() and len(grads_a) > 10
    for name in grads_a:
        assert torch.allclose(grads_a[name], grads_b[name], atol=1e-6), name
