"""The GPT as the paper samples it: beam sampling that gives distinct, reproducible meshes, the KV cache
reorder, the 800-face context, the optimiser and schedule, close-vertex merging after decoding.

Toy GPTs and tiny meshes on the CPU.
"""

import dataclasses
import math

import numpy as np
import pytest
import torch
import trimesh
from torch import nn

from meshgpt_data.mesh.quantize import quantize_mesh
from meshgpt_model.nn.caches import KVCache
from meshgpt_model.nn.gpt import GPT, GPTConfig
from meshgpt_model.train.config import TrainConfig, train_config
from meshgpt_model.train.loop import Trainer
from meshgpt_model.train.optim import build_optimizer, build_scheduler, lr_factor, parameter_groups
from meshgpt_data.mesh.structure import soup_to_mesh


#: 32 codes + END, D = 6, 10 faces fit the context.
CODES = GPTConfig(vocab_size=33, codes_per_face=6, code_dim=8, max_faces=12, context_length=64,
                  n_layer=2, n_head=2, n_embd=32)


pytestmark = pytest.mark.usefixtures("one_thread")


def make_model(config: GPTConfig = CODES, seed: int = 0) -> GPT:
    torch.manual_seed(seed)
    return GPT(config, torch.randn(config.num_values, config.code_dim)).eval()


# -- bug 2 / departure 10: beam sampling ------------------------------------------------------------


def test_beam_sampling_gives_distinct_reproducible_sequences():
    model = make_model()

    def draw(seed: int, n: int = 4) -> list[list[int]]:
        g = torch.Generator().manual_seed(seed)
        # 61 tokens reach the 10-face limit, where END is forced (an untrained model's END is
        # never the step's best candidate before it)
        return [model.beam_search(3, 61, temperature=1.0, generator=g)[0][0] for _ in range(n)]

    first = draw(0)
    assert len({tuple(s) for s in first}) == len(first)  # distinct within one seed
    assert draw(0) == first  # reproducible
    assert draw(1) != first
    for s in first:  # whole faces, then END
        assert s[-1] == CODES.end_token and (len(s) - 1) % CODES.tokens_per_face == 0
    # Temperature 0 is the deterministic beam search: the same sequence whatever the generator.
    g = torch.Generator().manual_seed(0)
    plain = model.beam_search(3, 60)
    assert all(model.beam_search(3, 60, temperature=0.0, generator=g) == plain for _ in range(2))


# -- departure 11: the KV cache reorder copies the filled columns only ------------------------------


def test_kv_cache_reorder_copies_only_the_filled_columns():
    from torch.utils._python_dispatch import TorchDispatchMode

    class CountWrites(TorchDispatchMode):
        """Sums the elements every aten op of the reorder produces."""

        def __init__(self):
            super().__init__()
            self.elements = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            if func.__name__.split(".")[0] not in ("empty", "new_empty", "slice", "select", "alias", "view", "detach"):
                for t in out if isinstance(out, (tuple, list)) else [out]:
                    if isinstance(t, torch.Tensor):
                        self.elements += t.numel()
            return out

    b, nh, hs, capacity, filled = 3, 2, 5, 1000, 4
    cache = KVCache(n_layer=2, max_length=capacity)
    k = torch.arange(b * nh * filled * hs, dtype=torch.float32).reshape(b, nh, filled, hs)  # (B, nh, T, hs)
    for layer in range(2):
        cache.update(layer, k, -k)
    cache.advance(filled)
    index = torch.tensor([2, 0, 0])
    with CountWrites() as counter:
        cache.reorder(index)
    # 2 layers x keys and values x the filled (B, nh, 4, hs) block; the whole buffers would be 250x more.
    assert counter.elements == 2 * 2 * b * nh * filled * hs
    for layer in range(2):
        assert cache.keys[layer].shape == (3, nh, capacity, hs)  # the capacity is kept
        assert torch.equal(cache.keys[layer][:, :, :filled], k[index])
        assert torch.equal(cache.values[layer][:, :, :filled], -k[index])
    cache.reorder(torch.tensor([1, 1, 2, 0]))  # another row count
    assert cache.keys[0].shape == (4, nh, capacity, hs)
    assert torch.equal(cache.keys[0][:, :, :filled], k[index][[1, 1, 2, 0]])
    # The cache keeps working after a reorder: the next column lands after the filled ones.
    nxt = torch.ones(4, nh, 1, hs)
    keys, _ = cache.update(0, nxt, nxt)
    assert keys.shape == (4, nh, filled + 1, hs) and torch.equal(keys[:, :, filled:], nxt)


def test_beam_search_with_the_new_reorder_still_matches_full_scoring():
    # The cached beams must score like a full forward pass over the returned sequences.
    model = make_model(seed=3)
    beams = model.beam_search(4, 60, num_return=3)
    for tokens, score in beams:
        seq = tokens[:-1]
        idx = torch.tensor([[CODES.start_token, *seq]])
        logits, _ = model(idx)
        logp = model.constrain_logits(logits[0], torch.arange(len(tokens))).log_softmax(-1)
        assert score == pytest.approx(float(logp[torch.arange(len(tokens)), torch.tensor(tokens)].sum()), abs=1e-4)


# -- departure 12: a context for 800 faces -----------------------------------------------------------


def test_paper_800_preset_generates_up_to_800_faces():
    paper, long = GPTConfig.preset("paper"), GPTConfig.preset("paper-800")
    assert paper.max_generated_faces == 767 and paper.context_length == 4608
    assert long.context_length == 4802 and long.max_generated_faces == 800
    assert {k: v for k, v in long.to_dict().items() if k != "context_length"} == \
        {k: v for k, v in paper.to_dict().items() if k != "context_length"}


# -- departure 8: optimiser and schedule --------------------------------------------------------------


def test_warmup_then_cosine_to_the_floor():
    c = TrainConfig(max_steps=1000, lr=1e-4, warmup_steps=100, schedule="cosine", min_lr=6e-5)
    lrs = [c.lr * lr_factor(s, c) for s in range(1200)]
    assert lrs[0] == pytest.approx(1e-6) and lrs[49] == pytest.approx(5e-5) and lrs[99] == pytest.approx(1e-4)
    assert all(a <= b + 1e-15 for a, b in zip(lrs[:100], lrs[1:101]))  # rising during warm-up
    assert all(a >= b - 1e-15 for a, b in zip(lrs[100:1000], lrs[101:1001]))  # falling after
    assert lrs[550] == pytest.approx((1e-4 + 6e-5) / 2)  # half-way through the cosine
    assert lrs[1000] == pytest.approx(6e-5) and lrs[1199] == pytest.approx(6e-5)  # the floor
    constant = TrainConfig(warmup_steps=10)
    assert [lr_factor(s, constant) for s in (0, 9, 10, 500)] == [0.1, 1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="schedule"):
        TrainConfig(schedule="linear")


def test_presets_follow_the_authors_and_cli_options_override():
    ae, gpt = train_config("autoencoder", "paper"), train_config("gpt", "paper")
    assert (ae.lr, ae.warmup_steps, ae.schedule, ae.min_lr, ae.weight_decay, ae.amsgrad) == (1e-4, 2000, "cosine", 6e-5, 0.1, True)
    assert gpt.betas == (0.9, 0.95) and (gpt.schedule, gpt.min_lr, gpt.warmup_steps) == ("cosine", 6e-5, 2000)
    assert train_config("gpt", "tiny").betas == (0.9, 0.95)
    mine = train_config("gpt", "paper", lr=2e-3, warmup_steps=None, max_steps=50)
    assert (mine.lr, mine.warmup_steps, mine.max_steps) == (2e-3, 2000, 50)
    assert train_config("autoencoder", "paper", lr=1e-5).min_lr == 1e-5  # the floor never exceeds the peak
    with pytest.raises(ValueError, match="preset"):
        train_config("gpt", "huge")


def test_no_weight_decay_on_biases_norms_and_embeddings():
    from meshgpt_model.nn.autoencoder import AutoencoderConfig, MeshAutoencoder

    for model in (make_model(), MeshAutoencoder(AutoencoderConfig.preset("tiny"))):
        decay, plain = parameter_groups(model, 0.1)
        names = {id(p): n for n, p in model.named_parameters()}
        decayed = {names[id(p)] for p in decay["params"]}
        assert decay["weight_decay"] == 0.1 and plain["weight_decay"] == 0.0
        assert len(decay["params"]) + len(plain["params"]) == len(list(model.parameters()))
        for name, p in model.named_parameters():
            owner = model.get_submodule(name.rsplit(".", 1)[0]) if "." in name else model
            expect_plain = (name.endswith("bias") or p.ndim == 1
                            or isinstance(owner, (nn.Embedding, nn.LayerNorm, nn.BatchNorm1d)))
            assert (name not in decayed) == expect_plain, name
    gpt = make_model()
    decayed = {n for n, p in gpt.named_parameters() if any(p is q for q in parameter_groups(gpt, 0.1)[0]["params"])}
    assert "face_position.weight" not in decayed and "start_embedding" not in decayed
    assert "blocks.0.attn.c_attn.weight" in decayed and "code_proj.weight" in decayed


def test_optimizer_and_scheduler_drive_the_learning_rate(tmp_path):
    model = make_model()
    c = TrainConfig(max_steps=20, lr=1e-3, warmup_steps=5, schedule="cosine", min_lr=1e-4, betas=(0.9, 0.95),
                    weight_decay=0.1)
    opt = build_optimizer(model, c)
    sched = build_scheduler(opt, c)
    assert opt.defaults["betas"] == (0.9, 0.95)
    seen = []
    for _ in range(20):
        seen.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert seen == pytest.approx([1e-3 * lr_factor(s, c) for s in range(20)])
    assert all(g["lr"] == opt.param_groups[0]["lr"] for g in opt.param_groups)
    assert math.isclose(opt.param_groups[0]["lr"], 1e-4)
    # The trainer builds the same optimiser and schedule from its config.
    trainer = Trainer(make_model(), {}, [], lambda items: items, tmp_path, dataclasses.replace(c, device="cpu"),
                               progress=False)
    assert [g["weight_decay"] for g in trainer.optimizer.param_groups] == [0.1, 0.0]
    assert trainer.optimizer.param_groups[0]["betas"] == (0.9, 0.95)
    assert trainer.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3 * lr_factor(0, c))


# -- departure 9: close vertices merge after decoding ------------------------------------------------


def test_merging_closes_the_cracks_of_one_bin_noise():
    sphere = trimesh.creation.icosphere(subdivisions=2)  # 320 faces, watertight
    v = sphere.vertices / (sphere.vertices.max(0) - sphere.vertices.min(0)).max()
    q, f = quantize_mesh(v, sphere.faces)
    coords = q[f].reshape(-1, 9).astype(np.int64)  # the decoder's output for a perfect reconstruction
    rng = np.random.default_rng(0)
    noisy = coords.copy().reshape(-1, 3, 3)
    # One-bin misses: a fifth of the corners move by one bin along one axis (a shared vertex then
    # decodes to two positions in different faces).
    hit = rng.random(noisy.shape[:2]) < 0.2
    axis = rng.integers(0, 3, noisy.shape[:2])
    step = rng.choice([-1, 1], noisy.shape[:2])
    for (face, corner) in zip(*np.nonzero(hit)):
        noisy[face, corner, axis[face, corner]] += step[face, corner]
    noisy = noisy.clip(0, 127).reshape(-1, 9)

    exact_v, exact_f = soup_to_mesh(coords, 128, merge_distance=0.0)
    assert trimesh.Trimesh(exact_v, exact_f, process=False).is_watertight
    cracked = trimesh.Trimesh(*soup_to_mesh(noisy, 128, merge_distance=0.0), process=False)
    assert not cracked.is_watertight and len(cracked.vertices) > len(q)
    merged_v, merged_f = soup_to_mesh(noisy, 128)  # the default: 1 % of the bounding-box diagonal
    merged = trimesh.Trimesh(merged_v, merged_f, process=False)
    assert merged.is_watertight and len(merged.vertices) == len(q) and len(merged.faces) == len(f)
    # Every merged vertex sits within one bin (per axis) of the vertex it stands for.
    true = (q + 0.5) / 128 - 0.5
    nearest = np.abs(merged_v[:, None, :] - true[None]).max(-1).min(1)
    assert nearest.max() <= 1 / 128 + 1e-9
    with pytest.raises(ValueError, match="merge_distance"):
        soup_to_mesh(coords, 128, merge_distance=-1.0)


# -- the paper preset's warm-up ends inside the run ---------------------------------------------------


def test_a_cosine_schedule_whose_warmup_outlasts_the_run_is_refused(tmp_path, capsys):
    # The paper preset warms up for 2,000 steps; at the default 1,000 the rate peaked at half of
    # --lr and the cosine never ran.
    paper = train_config("gpt", "paper", device="cpu")
    assert (paper.max_steps, paper.warmup_steps, paper.schedule) == (1000, 2000, "cosine")
    trainer = Trainer(make_model(), {}, [], lambda items: items, tmp_path, paper, progress=False)
    with pytest.raises(ValueError, match="warm-up lasts 2000 steps but the run has 1000 steps"):
        trainer.train()
    assert not (tmp_path / "checkpoint").exists()
    trainer.check_schedule(2001)  # a real schedule passes
    with pytest.raises(ValueError, match="--decay-steps 1500"):
        trainer.config = dataclasses.replace(paper, decay_steps=1500)
        trainer.check_schedule(5000)
    # A constant schedule (the tiny presets) only warns: short smoke runs stay possible.
    trainer.config = train_config("gpt", "tiny", device="cpu", max_steps=20)
    trainer.check_schedule(20)
    assert "warm-up lasts 100 steps, the run 20" in capsys.readouterr().err


def test_every_documented_paper_preset_training_command_trains_a_real_schedule():
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    texts = [root / "README.md", *sorted((root / "docs").glob("*.md"))]
    commands = []
    for path in texts:
        text = path.read_text().replace("\\\n", " ")
        commands += [line for line in text.splitlines() if re.search(r"train (autoencoder|gpt)\b.*--preset paper", line)]
    assert commands  # the README documents the paper preset
    for line in commands:
        steps = re.search(r"--max-steps (\d+)", line)
        assert steps and int(steps.group(1)) > 2000 or "--epochs" in line, line
