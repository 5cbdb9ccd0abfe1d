"""meshgpt-model train gpt, sample and complete, through the CLI, on a tiny frozen autoencoder."""

import json
import os

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torch_geometric")

from typer.testing import CliRunner  # noqa: E402

from meshgpt_data.formats.tokenized import TokenizedDataset  # noqa: E402
from meshgpt_model.cli import app  # noqa: E402
from meshgpt_model.train.data import collate_meshes  # noqa: E402
from meshgpt_model.inference.sample import tokens_to_mesh  # noqa: E402
from meshgpt_model.train.gpt_run import MeshGPTRun  # noqa: E402

runner = CliRunner()


pytestmark = pytest.mark.usefixtures("one_thread")
COMMON = ["--preset", "tiny", "--batch-size", "2", "--grad-accum", "1", "--lr", "1e-3", "--device", "cpu", "--log-every", "1"]


@pytest.fixture(scope="module")
def autoencoder(tokenized, tmp_path_factory):
    out = tmp_path_factory.mktemp("ae") / "ae"
    r = runner.invoke(app, ["train", "autoencoder", "--data", str(tokenized), "--out", str(out), "--max-steps", "4", *COMMON])
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture(scope="module")
def gpt(tokenized, autoencoder, tmp_path_factory):
    out = tmp_path_factory.mktemp("gpt") / "gpt"
    r = runner.invoke(app, ["train", "gpt", "--data", str(tokenized), "--autoencoder", str(autoencoder), "--out", str(out), "--max-steps", "4", *COMMON])
    assert r.exit_code == 0, r.output
    return out


def test_gpt_run_holds_the_frozen_autoencoder(gpt, autoencoder):
    from meshgpt_model.nn.autoencoder import MeshAutoencoder

    run = MeshGPTRun.load(gpt)
    ae = MeshAutoencoder.load(autoencoder / "checkpoint")
    for k, v in ae.state_dict().items():
        assert torch.equal(run.autoencoder.state_dict()[k], v), k  # not trained by the GPT run
    assert torch.equal(run.gpt.code_embeddings, ae.quantizer.codebook)
    rows = (gpt / "metrics.csv").read_text().splitlines()
    assert len(rows) == 5 and rows[0].startswith("step,lr,loss")


def test_sample_writes_meshes_and_manifest(gpt, tmp_path):
    out = tmp_path / "samples"
    # at most 24 faces: the untrained model would otherwise run to the context's 256 faces, twice
    sample = ["--num", "3", "--seed", "1", "--beam", "0", "--max-faces", "24", "--device", "cpu"]
    r = runner.invoke(app, ["sample", str(gpt), "--out", str(out), *sample])
    assert r.exit_code == 0, r.output
    records = [json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()]
    assert len(records) == 3
    run = MeshGPTRun.load(gpt)
    for rec in records:
        assert {"faces", "vertices", "tokens", "seconds", "structure"} <= set(rec)
        text = (out / rec["file"]).read_text()
        assert text.count("\nf ") == rec["faces"] <= 24
        assert rec["tokens"] <= 24 * run.per_face + 1
        if rec["ended"]:
            assert (rec["tokens"] - 1) % run.per_face == 0  # END only at a face boundary
        # The decoded soup's structure, as `evaluate generation` reads it: every decoded face counted
        # (the written mesh has lost the ones welding dropped).
        s = rec["structure"]
        assert s["faces"] == (rec["tokens"] - rec["ended"]) // run.per_face >= rec["faces"]
        assert s["ended"] == rec["ended"] and isinstance(s["valid"], bool)
    again = tmp_path / "again"
    runner.invoke(app, ["sample", str(gpt), "--out", str(again), *sample])
    assert [(again / r["file"]).read_text() for r in records] == [(out / r["file"]).read_text() for r in records]


def test_complete_keeps_the_partial_mesh(gpt, tokenized, tmp_path):
    from meshgpt_data.mesh.quantize import dequantize
    from meshgpt_data.mesh.reading import obj_text
    from meshgpt_model.inference.prompts import partial_prefix

    mesh = TokenizedDataset(tokenized)[0]
    half = mesh.faces[: len(mesh.faces) // 2]
    partial = tmp_path / "partial.obj"
    partial.write_text(obj_text(dequantize(mesh.vertices), half))
    prefix = partial_prefix(gpt, partial, up_axis="z", device="cpu")
    assert len(prefix) % 6 == 0 and len(prefix) > 0
    r = runner.invoke(app, ["complete", str(gpt), "--partial", str(partial), "--out", str(tmp_path / "c"), "--num", "2",
                            "--up-axis", "z", "--temperature", "0", "--max-faces", str(len(prefix) // 6 + 4), "--device", "cpu"])
    assert r.exit_code == 0, r.output
    records = [json.loads(x) for x in (tmp_path / "c" / "manifest.jsonl").read_text().splitlines()]
    assert len(records) == 2 and all(rec["tokens"] >= len(prefix) for rec in records)


def test_coordinates_baseline_and_fine_tuning(gpt, tokenized, autoencoder, tmp_path):
    out = tmp_path / "coords"
    r = runner.invoke(app, ["train", "gpt", "--data", str(tokenized), "--autoencoder", str(autoencoder), "--out", str(out),
                            "--tokens", "coordinates", "--max-steps", "2", *COMMON])
    assert r.exit_code == 0, r.output
    run = MeshGPTRun.load(out)
    assert run.per_face == 9 and run.gpt.config.tokens == "coordinates"
    v, f = tokens_to_mesh(run, [0, 0, 0, 10, 0, 0, 0, 10, 0, run.gpt.config.end_token])
    assert f.shape == (1, 3)
    tuned = tmp_path / "chairs"
    r = runner.invoke(app, ["train", "gpt", "--data", str(tokenized), "--autoencoder", str(autoencoder), "--out", str(tuned),
                            "--init-from", str(gpt), "--categories", "chair", "--max-steps", "1", *COMMON, "--batch-size", "1"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["train", "gpt", "--data", str(tokenized), "--autoencoder", str(autoencoder), "--out", str(tmp_path / "x"),
                            "--init-from", str(out), "--max-steps", "1", *COMMON])
    assert r.exit_code == 2 and "another GPT configuration" in r.output


def test_hierarchical_gpt_trains_and_samples_through_the_cli(gpt, tokenized, autoencoder, tmp_path):
    """``train gpt --fine-layers 1``: the run's checkpoint is the hierarchical GPT (its context
    the whole 800-face sequence), and ``sample`` (ancestral and beam) reads it from there."""
    out = tmp_path / "hier"
    r = runner.invoke(app, ["train", "gpt", "--data", str(tokenized), "--autoencoder", str(autoencoder), "--out", str(out),
                            "--fine-layers", "1", "--max-steps", "2", *COMMON])
    assert r.exit_code == 0, r.output
    run = MeshGPTRun.load(out)
    c = run.gpt.config
    assert c.fine_layers == 1 and len(run.gpt.fine_blocks) == 1 and c.context_length == 9 * 800 + 1
    assert run.flops_per_token() < MeshGPTRun.load(gpt).flops_per_token()
    for beam in ("0", "2"):
        samples = tmp_path / f"s{beam}"
        r = runner.invoke(app, ["sample", str(out), "--out", str(samples), "--num", "2", "--beam", beam,
                                "--max-faces", "6", "--device", "cpu"])
        assert r.exit_code == 0, r.output
        records = [json.loads(x) for x in (samples / "manifest.jsonl").read_text().splitlines()]
        assert len(records) == 2 and all(0 < rec["tokens"] <= 6 * 9 + 1 for rec in records)
    # A hierarchical run is another configuration: no fine-tuning across.
    r = runner.invoke(app, ["train", "gpt", "--data", str(tokenized), "--autoencoder", str(autoencoder), "--out", str(tmp_path / "x"),
                            "--init-from", str(gpt), "--fine-layers", "1", "--max-steps", "1", *COMMON])
    assert r.exit_code == 2 and "another GPT configuration" in r.output


def test_sampler_decodes_codes_like_the_autoencoder(gpt, tokenized):
    """A known code sequence (a mesh's own codes) decodes in the sampler exactly as the
    autoencoder's reconstruction of that mesh does. (With an autoencoder trained to 100 %,
    bench/overfit_meshgpt.py shows the full round trip regenerating the mesh itself.)"""
    import numpy as np

    from meshgpt_data.mesh.structure import soup_to_mesh
    from meshgpt_model.train.data import collate_meshes, mesh_item

    run = MeshGPTRun.load(gpt)
    mesh = TokenizedDataset(tokenized)[0]
    batch = collate_meshes([mesh_item(mesh.vertices, mesh.faces, mesh.adjacency)])
    codes = run.sequences(batch)[0].tolist()
    assert len(codes) == run.gpt.config.codes_per_face * len(mesh.faces) == 9 * len(mesh.faces)
    v, f = tokens_to_mesh(run, codes + [run.gpt.config.end_token])
    c, m = run.autoencoder.encode(batch)
    rv, rf = soup_to_mesh(run.autoencoder.decode_codes(c, m)["coordinates"][0].numpy(), 128)
    assert np.array_equal(v, rv) and np.array_equal(f, rf)


def test_long_sequences_train_as_windows(autoencoder, tokenized):
    """A mesh longer than the context trains on one window of it, at its absolute positions."""
    import dataclasses

    from meshgpt_model.nn.autoencoder import MeshAutoencoder
    from meshgpt_model.nn.gpt import GPTConfig
    from meshgpt_model.train.data import collate_meshes, mesh_item

    ae = MeshAutoencoder.load(autoencoder / "checkpoint")
    config = dataclasses.replace(GPTConfig.preset("tiny").with_autoencoder(ae.config), context_length=73)
    run = MeshGPTRun(ae, config).train()
    mesh = max(TokenizedDataset(tokenized), key=lambda m: len(m.faces))
    d = config.tokens_per_face  # 9: the tiny autoencoder's D
    assert d * len(mesh.faces) + 1 > 2 * config.context_length
    assert run.window_stride() == 36  # half the context (36.5), whole faces
    batch = collate_meshes([mesh_item(mesh.vertices, mesh.faces, mesh.adjacency)])
    seen = set()
    calls = []
    original = run.gpt.forward

    def spy(tokens, targets=None, start_position=0, **kw):
        calls.append((tokens.shape[1], int(start_position[0])))
        return original(tokens, targets, start_position=start_position, **kw)

    run.gpt.forward = spy
    torch.manual_seed(0)
    for _ in range(8):
        loss = run(batch)["loss"]
        assert torch.isfinite(loss) and loss.requires_grad
    for length, start in calls:
        assert length == config.context_length and start % d == 0
        seen.add(start)
    assert len(seen) > 1  # different windows are drawn


def test_length_groups_give_the_one_batch_loss_and_gradients(autoencoder, tokenized):
    """A training step runs its examples in length groups (length_groups): the loss and every
    gradient equal those of the batch padded to its longest example in one call."""
    from meshgpt_model.nn.gpt import GPTConfig
    from meshgpt_model.nn.autoencoder import MeshAutoencoder
    from meshgpt_model.train.data import MeshTokenDataset, collate_meshes

    ae = MeshAutoencoder.load(autoencoder / "checkpoint")
    torch.manual_seed(0)
    run = MeshGPTRun(ae, GPTConfig.preset("tiny").with_autoencoder(ae.config)).train()
    dataset = MeshTokenDataset(tokenized, split=["train"])
    batch = collate_meshes([dataset[i] for i in range(min(6, len(dataset)))])
    assert len(set(batch["face_counts"].tolist())) > 1  # lengths differ, so grouping matters
    results = {}
    for name, overhead in (("groups", 0), ("one_batch", 10 ** 9)):
        run.group_overhead = lambda device, o=overhead: o
        torch.manual_seed(1)  # the same windows
        run.zero_grad()
        out = run(batch)
        out["loss"].backward()
        results[name] = (out, {n: p.grad.clone() for n, p in run.gpt.named_parameters() if p.grad is not None})
    (grouped, g_grads), (whole, w_grads) = results["groups"], results["one_batch"]
    assert grouped["tokens"] == whole["tokens"] == int(batch["face_counts"].sum()) * run.per_face + len(batch["face_counts"])
    assert torch.allclose(grouped["loss"], whole["loss"], atol=1e-5)
    assert g_grads.keys() == w_grads.keys() and g_grads
    for n in g_grads:
        assert torch.allclose(g_grads[n], w_grads[n], atol=1e-6, rtol=1e-4), n
    del run.group_overhead
    assert run.group_overhead(torch.device("cpu")) == 256
    assert run.group_overhead(torch.device("meta")) == run.gpt.config.context_length


def test_beam_samples_with_one_seed_differ_and_repeat(gpt, tmp_path, monkeypatch):
    # `--beam N --num M` once wrote M identical meshes. The token sequences are
    # compared (a 4-step autoencoder decodes many sequences to the same few faces).
    import meshgpt_model.inference.sample as sampling

    seen = []
    decode = sampling.decode_tokens
    monkeypatch.setattr(sampling, "decode_tokens", lambda model, tokens, *rule: (seen.append(tuple(tokens)), decode(model, tokens, *rule))[1])
    args = ["sample", str(gpt), "--num", "3", "--beam", "3", "--seed", "0", "--max-faces", "6", "--device", "cpu"]
    runs = []
    for name in ("a", "b"):
        seen.clear()
        r = runner.invoke(app, [*args, "--out", str(tmp_path / name)])
        assert r.exit_code == 0, r.output
        runs.append(list(seen))
    assert len(runs[0]) == 3 and len(set(runs[0])) == 3  # distinct
    assert runs[1] == runs[0]  # reproducible
    records = [json.loads(x) for x in (tmp_path / "a" / "manifest.jsonl").read_text().splitlines()]
    assert all(rec["beam"] == 3 and rec["tokens"] <= 6 * 9 + 1 for rec in records)  # 6 faces of D = 9 + END


def test_sample_defaults_to_plain_sampling_at_temperature_half(gpt, tmp_path):
    # The measured default (docs/micro_benchmark.md): beam sampling with Gumbel noise gave no valid
    # mesh, plain sampling at 0.5 the most.
    r = runner.invoke(app, ["sample", str(gpt), "--out", str(tmp_path), "--num", "1", "--max-faces", "2", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    (rec,) = [json.loads(x) for x in (tmp_path / "manifest.jsonl").read_text().splitlines()]
    assert rec["beam"] == 0 and rec["temperature"] == 0.5
    r = runner.invoke(app, ["sample", str(gpt), "--out", str(tmp_path / "b"), "--beam", "6", "--top-k", "200",
                            "--device", "cpu"])
    assert r.exit_code == 2 and "--beam 0" in r.output


def test_init_from_refuses_another_autoencoder(gpt, tokenized, tmp_path):
    # The GPT's frozen code table must never be replaced by another run's codebook.
    other = tmp_path / "ae2"
    r = runner.invoke(app, ["train", "autoencoder", "--data", str(tokenized), "--out", str(other), "--max-steps", "1",
                            *COMMON, "--seed", "1"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["train", "gpt", "--data", str(tokenized), "--autoencoder", str(other), "--out", str(tmp_path / "g"),
                            "--init-from", str(gpt), "--max-steps", "1", *COMMON])
    assert r.exit_code == 2 and "another autoencoder" in r.output
    assert not (tmp_path / "g" / "checkpoint").exists()



@pytest.mark.slow
def test_augment_draws_cycle_and_cache_codes_resuming_exactly(gpt, autoencoder, tokenized, tmp_path, monkeypatch):
    """--augment-draws N: epoch e reuses epoch e - N's augmentation; each (mesh, draw) is encoded
    once, alone, to the codes a batched encode gives; a resumed run (its cache empty) ends where
    a straight run does."""
    from meshgpt_model.train.data import MeshTokenDataset, collate_meshes

    fresh = MeshTokenDataset(tokenized, split="train", augment=True, seed=3)
    cycled = MeshTokenDataset(tokenized, split="train", augment=True, seed=3, augment_draws=2)

    def item(ds, epoch, i=0):
        ds.set_epoch(epoch)
        return ds[i]

    for e in (0, 1):  # the first N epochs are the fresh augmentations
        a, b = item(fresh, e), item(cycled, e)
        assert torch.equal(a["vertices"], b["vertices"]) and torch.equal(a["faces"], b["faces"]) and b["draw"] == e
    assert torch.equal(item(cycled, 2)["vertices"], item(cycled, 0)["vertices"])
    assert not torch.equal(item(fresh, 2)["vertices"], item(fresh, 0)["vertices"])
    assert not torch.equal(item(cycled, 1)["vertices"], item(cycled, 0)["vertices"])

    run = MeshGPTRun.load(gpt)
    calls = []
    encode = run.autoencoder.encode
    monkeypatch.setattr(run.autoencoder, "encode", lambda batch: calls.append(len(batch["faces"])) or encode(batch))
    cycled.set_epoch(1)
    batch = collate_meshes([cycled[i] for i in range(3)])
    plain = run.sequences(batch)  # one batched encode, no cache
    cached = run.sequences(batch, cache=True)  # three single-mesh encodes
    again = run.sequences(batch, cache=True)  # all from the cache
    assert calls == [3, 1, 1, 1]
    for p, c, g in zip(plain, cached, again):
        assert torch.equal(p, c) and torch.equal(c, g) and c.dtype == torch.int64

    def train(out, steps, *extra):
        r = runner.invoke(app, ["train", "gpt", "--data", str(tokenized), "--autoencoder", str(autoencoder),
                                "--out", str(out), "--max-steps", str(steps), "--augment-draws", "2",
                                "--checkpoint-every", "1000", *COMMON, *extra])
        assert r.exit_code == 0, r.output

    n_train = len(MeshTokenDataset(tokenized, split=["train", "pretrain"]))
    steps = 3 * -(-n_train // 2)  # three epochs of batch 2: the third reads the cache
    train(tmp_path / "straight", steps)
    train(tmp_path / "resumed", steps // 2)
    train(tmp_path / "resumed", steps, "--resume")
    a = MeshGPTRun.load(tmp_path / "straight").gpt.state_dict()
    b = MeshGPTRun.load(tmp_path / "resumed").gpt.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_gpt_step_profile_bench_reports_its_parts(autoencoder, tokenized):
    """bench/gpt_step_profile.py runs on the user's data and its figures hang together."""
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[2] / "bench" / "gpt_step_profile.py"
    r = subprocess.run([sys.executable, str(script), "--data", str(tokenized), "--autoencoder", str(autoencoder),
                        "--batches", "1", "--batch-size", "2", "--threads", "1"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    seconds = out["seconds_median"]
    assert set(seconds) == {"augment", "encode_one_by_one", "encode_batched", "gpt_step", "gpt_step_one_padded_batch",
                            "gpt_step_one_padded_batch_all_logits"}
    assert all(v > 0 for v in seconds.values())
    assert out["gpt_step_tokens_per_s"] == round(out["tokens_per_batch_median"] / seconds["gpt_step"])
    assert out["tokens_per_batch_median"] > 0 and out["batch_size"] == 2


def test_sample_prompted_with_training_shapes_keeps_each_prompt(gpt, tokenized, tmp_path, monkeypatch):
    # The authors' inference: every mesh starts with the first faces of a random training shape.
    import meshgpt_model.inference.sample as sampling
    from meshgpt_model.train.data import MeshTokenDataset

    seen = []
    decode = sampling.decode_tokens
    monkeypatch.setattr(sampling, "decode_tokens", lambda model, tokens, *rule: (seen.append(list(tokens)), decode(model, tokens, *rule))[1])
    args = ["sample", str(gpt), "--num", "3", "--beam", "0", "--seed", "2", "--max-faces", "6", "--device", "cpu",
            "--prompt-from", str(tokenized), "--prompt-faces", "2"]
    r = runner.invoke(app, [*args, "--out", str(tmp_path / "a")])
    assert r.exit_code == 0, r.output
    records = [json.loads(x) for x in (tmp_path / "a" / "manifest.jsonl").read_text().splitlines()]
    run = MeshGPTRun.load(gpt)
    train = MeshTokenDataset(tokenized, split=["train", "pretrain"])
    ids = [train.data[i].id for i in range(len(train))]
    d = run.per_face
    for rec, tokens in zip(records, seen):
        assert rec["prompt"]["faces"] == 2 and rec["prompt"]["id"] in ids
        batch = collate_meshes([train[ids.index(rec["prompt"]["id"])]])
        assert tokens[: 2 * d] == run.sequences(batch)[0].tolist()[: 2 * d]  # the prompt is kept
    seen.clear()
    runner.invoke(app, [*args, "--out", str(tmp_path / "b")])
    assert [json.loads(x)["prompt"] for x in (tmp_path / "b" / "manifest.jsonl").read_text().splitlines()] == \
        [rec["prompt"] for rec in records]  # the seed picks the same shapes
    r = runner.invoke(app, ["sample", str(gpt), "--out", str(tmp_path / "c"), "--beam", "0", "--length-penalty", "1",
                            "--device", "cpu"])
    assert r.exit_code == 2 and "--beam" in r.output


def test_coordinates_baseline_needs_no_autoencoder(tokenized, tmp_path):
    # Its tokens are the coordinates themselves: it trains without an autoencoder run (so it can
    # train beside one), takes its bins from the dataset, samples and fine-tunes.
    out = tmp_path / "coords"
    r = runner.invoke(app, ["train", "gpt", "--data", str(tokenized), "--out", str(out), "--tokens", "coordinates",
                            "--max-steps", "2", *COMMON])
    assert r.exit_code == 0, r.output
    run = MeshGPTRun.load(out)
    assert run.autoencoder is None and run.levels == TokenizedDataset(tokenized).levels == run.gpt.config.levels
    assert json.loads((out / "checkpoint" / "config.json").read_text())["autoencoder"] is None
    r = runner.invoke(app, ["sample", str(out), "--out", str(tmp_path / "s"), "--num", "2", "--beam", "0",
                            "--max-faces", "6", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    assert len((tmp_path / "s" / "manifest.jsonl").read_text().splitlines()) == 2
    r = runner.invoke(app, ["train", "gpt", "--data", str(tokenized), "--out", str(tmp_path / "tuned"), "--tokens",
                            "coordinates", "--init-from", str(out), "--categories", "chair", "--max-steps", "1", *COMMON,
                            "--batch-size", "1"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["train", "gpt", "--data", str(tokenized), "--out", str(tmp_path / "codes"), "--max-steps", "1", *COMMON])
    assert r.exit_code == 2 and "--autoencoder is required" in r.output


# -- sampling as a user sees it: progress inside each mesh, each mesh kept as soon as it is done ----


def sample_cli(*args) -> list[str]:
    import sys
    from pathlib import Path

    return [str(Path(sys.executable).parent / "meshgpt-model"), *map(str, args)]


@pytest.mark.slow
def test_sample_and_complete_show_progress_inside_each_mesh_on_stderr(gpt, tokenized, tmp_path):
    import subprocess

    from meshgpt_data.mesh.quantize import dequantize
    from meshgpt_data.mesh.reading import obj_text

    r = subprocess.run(sample_cli("sample", gpt, "--out", tmp_path / "s", "--num", "2", "--beam", "2", "--max-faces", "40",
                                  "--device", "cpu", "--progress-every", "0.1"),
                       capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr
    assert r.stdout == ""
    lines = r.stderr.splitlines()
    # up front: how long a mesh can run, and how to bound it
    assert lines[0].startswith("sample: 2 meshes from ") and "beam search, width 2" in lines[0]
    assert "each ends at END or after 361 tokens (40 faces, --max-faces)" in lines[0]  # 40 faces x 9 codes + END
    inside = [x for x in lines if x.startswith("sample 1/2: ") and "faces so far" in x]
    assert inside and any("tokens/s" in x and "this mesh at most" in x and "all at most" in x for x in inside), lines
    assert [x.split(":")[0] for x in lines if x.startswith("wrote sample-")] == ["wrote sample-0000.obj", "wrote sample-0001.obj"]
    assert lines[-1] == f"wrote 2 meshes to {tmp_path / 's'} (manifest {tmp_path / 's' / 'manifest.jsonl'})"

    mesh = TokenizedDataset(tokenized)[0]
    partial = tmp_path / "partial.obj"
    partial.write_text(obj_text(dequantize(mesh.vertices), mesh.faces[:4]))
    r = subprocess.run(sample_cli("complete", gpt, "--partial", partial, "--up-axis", "z", "--out", tmp_path / "c",
                                  "--num", "1", "--beam", "0", "--max-faces", "8", "--device", "cpu"),
                       capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr
    assert r.stderr.splitlines()[0].startswith("completion: 1 mesh from ")
    assert r.stderr.splitlines()[-1].startswith("wrote 1 completion of ")


@pytest.mark.slow
def test_ctrl_c_during_sampling_keeps_every_finished_mesh_and_says_so(gpt, tmp_path):
    import signal
    import subprocess
    import time

    out = tmp_path / "s"
    proc = subprocess.Popen(sample_cli("sample", gpt, "--out", out, "--num", "500", "--beam", "0", "--batch-size", "1",
                                       "--max-faces", "30", "--device", "cpu"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.time() + 120
    manifest = out / "manifest.jsonl"
    while time.time() < deadline and not (manifest.exists() and manifest.read_text().count("\n") >= 2):
        time.sleep(0.05)  # each mesh's manifest line is there as soon as the mesh is (flushed)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    records = [json.loads(x) for x in manifest.read_text().splitlines()]
    assert 2 <= len(records) < 500
    last = stderr.strip().splitlines()[-1]
    assert last == (f"interrupted: kept {len(records)} finished meshes ({records[0]['file']} .. {records[-1]['file']}) "
                    f"and their manifest lines in {out}; the one under way was dropped")
    files = sorted(p.name for p in out.iterdir() if p.name != "manifest.jsonl")
    assert files == sorted(rec["file"] for rec in records)  # no half-written mesh, none unlisted
    for rec in records:
        assert (out / rec["file"]).read_text().count("\nf ") == rec["faces"]


def test_a_ctrl_c_swallowed_by_a_library_still_stops_sampling_after_that_mesh(gpt, tmp_path, monkeypatch):
    # Code that catches every exception (trimesh has many `except BaseException`) can swallow
    # the KeyboardInterrupt of a Ctrl-C; sampling must still stop, at the next mesh boundary,
    # and keep what it wrote. Without the noted signal it ran on to --num.
    import signal
    import threading
    import time

    from meshgpt_model.inference import sample as sampling

    assert threading.current_thread() is threading.main_thread()  # where signal handlers run
    real, calls = sampling.soup_to_mesh, []

    def swallowing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(1.0)  # the handler runs here and its KeyboardInterrupt is swallowed
            except BaseException:
                pass
        return real(*args, **kwargs)

    monkeypatch.setattr(sampling, "soup_to_mesh", swallowing)
    out = tmp_path / "s"
    with pytest.raises(sampling.SamplingStopped) as stopped:
        sampling.sample_meshes(gpt, out, num=6, beam=0, batch_size=1, max_faces=4, device="cpu", progress=False)
    assert stopped.value.signum == signal.SIGINT
    kept = [r["file"] for r in stopped.value.records]
    assert 1 <= len(kept) < 6  # stopped after the mesh whose decoding swallowed it
    assert sorted(p.name for p in out.iterdir()) == sorted(["manifest.jsonl", *kept])
    assert len((out / "manifest.jsonl").read_text().splitlines()) == len(kept)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored


def test_fine_layers_default_to_the_presets_layout(tokenized, tmp_path):
    # Left out, --fine-layers is the preset's (flat for both); given, it overrides.
    common = [c for c in COMMON if c not in ("--preset", "tiny")]
    seen = {}
    for name, preset, extra in (("micro", "micro", []), ("micro-hier", "micro", ["--fine-layers", "1"]),
                                ("tiny", "tiny", []), ("tiny-hier", "tiny", ["--fine-layers", "2"])):
        r = runner.invoke(app, ["train", "gpt", "--data", str(tokenized), "--out", str(tmp_path / name), "--tokens",
                                "coordinates", "--preset", preset, "--max-steps", "1", "--warmup-steps", "0", "--no-evaluate", *common,
                                *extra])
        assert r.exit_code == 0, r.output
        seen[name] = MeshGPTRun.load(tmp_path / name).gpt.config.fine_layers
    assert seen == {"micro": 0, "micro-hier": 1, "tiny": 0, "tiny-hier": 2}
