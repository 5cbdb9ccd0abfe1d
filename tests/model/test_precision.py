"""--precision bf16 on CPU, the stand-in for the CUDA path: training steps, evaluation, encoding
and sampling under bf16 autocast run without dtype errors, losses stay finite and close to fp32,
and the parts that must be fp32 (batch norms, quantizer, encode) are."""

import csv
import json
import math

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torch_geometric")

from typer.testing import CliRunner  # noqa: E402

from meshgpt_data.formats.tokenized import TokenizedDataset  # noqa: E402
from meshgpt_model.cli import app  # noqa: E402
from meshgpt_model.nn.autoencoder import AutoencoderConfig, MeshAutoencoder  # noqa: E402
from meshgpt_model.train.data import collate_meshes, mesh_item  # noqa: E402
from meshgpt_model.train.device import autocast, resolve_precision  # noqa: E402

runner = CliRunner()
COMMON = ["--preset", "tiny", "--batch-size", "2", "--grad-accum", "1", "--lr", "1e-3", "--device", "cpu",
          "--log-every", "1", "--no-evaluate"]
#: bf16 keeps 8 mantissa bits (relative rounding 2^-9 ~ 0.2 %); through a few layers and 3 steps
#: the tiny models' losses move by well under 5 %: the tolerance on |loss_bf16 / loss_fp32 - 1|.
LOSS_TOLERANCE = 0.05


pytestmark = pytest.mark.usefixtures("one_thread")


def _losses(run) -> list[float]:
    return [float(r["loss"]) for r in csv.DictReader(open(run / "metrics.csv"))]


@pytest.fixture(scope="module")
def runs(tokenized, tmp_path_factory):
    """Autoencoder and GPT runs of 3 steps each, fp32 and bf16 (the GPT on the fp32 autoencoder)."""
    root = tmp_path_factory.mktemp("precision")
    out = {}
    for precision in ("fp32", "bf16"):
        ae = root / f"ae-{precision}"
        workers = ["--workers", "1"] if precision == "bf16" else []  # the CLI's loader workers, once
        r = runner.invoke(app, ["train", "autoencoder", "--data", str(tokenized), "--out", str(ae), "--max-steps", "3",
                                "--precision", precision, *workers, *COMMON])
        assert r.exit_code == 0, r.output
        out[("autoencoder", precision)] = ae
    for precision in ("fp32", "bf16"):
        gpt = root / f"gpt-{precision}"
        r = runner.invoke(app, ["train", "gpt", "--data", str(tokenized), "--autoencoder", str(out[("autoencoder", "fp32")]),
                                "--out", str(gpt), "--max-steps", "3", "--precision", precision, *COMMON])
        assert r.exit_code == 0, r.output
        out[("gpt", precision)] = gpt
    return out


def test_resolve_precision_defaults(monkeypatch):
    from meshgpt_model.train import device

    for fast, expected in ((True, "bf16"), (False, "fp32")):  # auto on a CPU: bf16 where it has the instructions
        monkeypatch.setattr(device, "cpu_has_fast_bf16", lambda fast=fast: fast)
        assert resolve_precision("auto", torch.device("cpu")) == expected
        assert resolve_precision("auto", torch.device("cpu"), training=False) == "fp32"  # sampling: CUDA only
        assert resolve_precision("fp32", torch.device("cpu")) == "fp32"
    assert resolve_precision("auto", torch.device("cuda")) == "bf16"
    assert resolve_precision("bf16", torch.device("cpu")) == "bf16"
    with pytest.raises(ValueError, match="precision must be one of"):
        resolve_precision("fp16", torch.device("cpu"))


def test_cpu_bf16_detection_reads_the_cpu_flags():
    from meshgpt_model.train.device import cpu_has_fast_bf16

    try:
        flags = next(line for line in open("/proc/cpuinfo") if line.startswith("flags")).split()
    except (OSError, StopIteration):
        flags = []
    assert cpu_has_fast_bf16() == bool({"avx512_bf16", "amx_bf16"} & set(flags))


@pytest.mark.parametrize("model", ["autoencoder", "gpt"])
def test_bf16_training_losses_are_finite_and_near_fp32(runs, model):
    fp32, bf16 = _losses(runs[(model, "fp32")]), _losses(runs[(model, "bf16")])
    assert len(fp32) == len(bf16) == 3
    assert all(math.isfinite(x) for x in bf16)
    for a, b in zip(fp32, bf16):
        assert abs(b / a - 1) < LOSS_TOLERANCE, (fp32, bf16)
    assert fp32 != bf16  # the bf16 run really ran in bf16 (same seed, otherwise same numbers)
    saved = json.loads((runs[(model, "bf16")] / "train_config.json").read_text())
    assert saved["precision"] == "bf16"
    assert saved["num_workers"] == (1 if model == "autoencoder" else 0)


def test_bf16_autocast_keeps_norms_and_quantizer_fp32_and_codes_unchanged(runs, tokenized):
    model = MeshAutoencoder.load(runs[("autoencoder", "fp32")] / "checkpoint").eval()
    ds = TokenizedDataset(tokenized, split="train")
    batch = collate_meshes([mesh_item(ds[i].vertices, ds[i].faces, ds[i].adjacency, i) for i in range(3)])
    seen = {}

    def record(name):
        def hook(module, inputs, output):
            out = output[0] if isinstance(output, tuple) else output
            seen.setdefault(name, out.dtype)  # the first call: forward under bf16
        return hook

    model.encoder.norms[0].register_forward_hook(record("encoder_norm"))
    model.encoder.convs[0].register_forward_hook(record("encoder_conv"))
    model.quantizer.register_forward_hook(record("quantizer"))
    with autocast(torch.device("cpu"), "bf16"):
        out = model(batch)
        codes_bf16, _ = model.encode(batch)
    assert seen == {"encoder_conv": torch.bfloat16, "encoder_norm": torch.float32, "quantizer": torch.float32}
    assert out["logits"].dtype == torch.bfloat16 and out["loss"].dtype == torch.float32
    codes_fp32, _ = model.encode(batch)
    assert torch.equal(codes_bf16, codes_fp32)  # encode is fp32 whatever the caller's autocast
    # The decoder's masked batch norm computes fp32 statistics: its running stats stay fp32 and
    # its eval output under bf16 matches the fp32 reference within bf16 rounding of the input.
    norm = model.decoder.stem_bn
    x = torch.randn(2, norm.num_features, 5)
    mask = torch.tensor([[True] * 5, [True, True, False, False, False]])
    ref = norm(x, mask)
    with autocast(torch.device("cpu"), "bf16"):
        low = norm(x.bfloat16(), mask)
    assert low.dtype == torch.bfloat16 and norm.running_mean.dtype == torch.float32
    assert torch.allclose(low.float(), ref, atol=0.05, rtol=0.02)


def test_bf16_train_mode_batch_norm_statistics_are_fp32():
    """Train-mode statistics over many rows: fp32 inside, so the running variance equals the
    fp32 computation on the same (bf16-rounded) inputs."""
    from meshgpt_model.nn.encoder import BatchNorm1dAnySize

    torch.manual_seed(0)
    x = (torch.randn(4096, 8) * 0.01 + 100.0).bfloat16()  # large mean, small spread: bf16 sums fail here
    a, b = BatchNorm1dAnySize(8), BatchNorm1dAnySize(8)
    a(x.float())
    with autocast(torch.device("cpu"), "bf16"):
        y = b(x)
    assert y.dtype == torch.float32
    assert torch.allclose(a.running_var, b.running_var) and torch.allclose(a.running_mean, b.running_mean)


def test_bf16_evaluate_and_sample(runs, tokenized, tmp_path):
    ae = runs[("autoencoder", "fp32")]
    results = {}
    for precision in ("fp32", "bf16"):
        r = runner.invoke(app, ["evaluate", "autoencoder", str(ae), "--data", str(tokenized), "--split", "all",
                                "--device", "cpu", "--precision", precision, "--json"])
        assert r.exit_code == 0, r.output
        results[precision] = json.loads(r.stdout.strip().splitlines()[-1])
    assert math.isfinite(results["bf16"]["cross_entropy"])
    assert abs(results["bf16"]["cross_entropy"] / results["fp32"]["cross_entropy"] - 1) < LOSS_TOLERANCE
    assert results["bf16"]["faces"] == results["fp32"]["faces"]
    for beam in ("0", "2"):
        out = tmp_path / f"samples-{beam}"
        r = runner.invoke(app, ["sample", str(runs[("gpt", "fp32")]), "--out", str(out), "--num", "2", "--beam", beam,
                                "--max-faces", "4", "--device", "cpu", "--precision", "bf16"])
        assert r.exit_code == 0, r.output
        records = [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
        assert len(records) == 2 and all(rec["tokens"] > 0 for rec in records)


#: bf16 weights and activations through the tiny GPT (each rounding 2^-9 relative, a few layers):
#: the tolerance on max |logit_bf16 - logit_fp32| as a fraction of the fp32 logits' spread.
LOGIT_TOLERANCE = 0.1


def test_bf16_sampling_loads_bf16_gpt_weights(runs, tokenized):
    """sample --precision bf16 holds the GPT's weights in bf16: the checkpoint's fp32 values
    rounded (read back with safetensors' own reader, cast with Tensor.to), the autoencoder fp32
    and frozen; teacher-forced logits on a training mesh stay within LOGIT_TOLERANCE of fp32."""
    from safetensors.torch import load_file

    from meshgpt_model.train.gpt_run import MeshGPTRun

    run = runs[("gpt", "fp32")]
    stored = load_file(str(run / "checkpoint" / "model.safetensors"))
    half = MeshGPTRun.load(run, gpt_dtype=torch.bfloat16)
    state = half.state_dict()
    for key, value in stored.items():
        want = value.to(torch.bfloat16) if key.startswith("gpt.") and value.is_floating_point() else value
        assert state[key].dtype == want.dtype and torch.equal(state[key], want), key
    assert not any(p.requires_grad for p in half.autoencoder.parameters())
    full = MeshGPTRun.load(run)
    ds = TokenizedDataset(tokenized, split="train")
    batch = collate_meshes([mesh_item(ds[0].vertices, ds[0].faces, ds[0].adjacency, 0)])
    sequence = full.sequences(batch)[0]
    assert torch.equal(half.sequences(batch)[0], sequence)  # the fp32 encoder gives the same tokens
    idx = torch.cat([torch.tensor([full.gpt.config.start_token]), sequence])[None, : full.gpt.config.context_length]
    with torch.no_grad():
        ref, low = full.gpt(idx)[0], half.gpt(idx)[0]
    assert low.dtype == torch.bfloat16
    assert (low.float() - ref).abs().max() <= LOGIT_TOLERANCE * ref.std()


def test_bad_precision_is_a_clear_error(runs, tmp_path):
    r = runner.invoke(app, ["sample", str(runs[("gpt", "fp32")]), "--out", str(tmp_path / "s"), "--precision", "fp16"])
    assert r.exit_code == 2 and "Invalid value for '--precision'" in r.output and "'auto', 'bf16', 'fp32'" in r.output


def test_throughput_columns_in_metrics(runs, tokenized, tmp_path, monkeypatch):
    """faces/s (every model), tokens/s (the GPT), MFU empty on a CPU; with a known peak the MFU is
    the model's FLOPs per token x tokens/s / peak."""
    ae_rows = list(csv.DictReader(open(runs[("autoencoder", "fp32")] / "metrics.csv")))
    gpt_rows = list(csv.DictReader(open(runs[("gpt", "fp32")] / "metrics.csv")))
    assert all(float(r["faces_per_s"]) > 0 and r["tokens_per_s"] == "" and r["mfu"] == "" for r in ae_rows)
    assert all(float(r["tokens_per_s"]) > 0 and r["mfu"] == "" for r in gpt_rows)
    # Faces per step against the data: 2 meshes a step; at most the data's 2 largest meshes' faces.
    ds = TokenizedDataset(tokenized)
    faces = sorted(len(ds[i].faces) for i in range(len(ds)))
    # tokens per step <= faces x D + 1 (END) per mesh: tokens/s / faces/s is at most D + 1/face.

    d = AutoencoderConfig.preset("tiny").codes_per_face  # 9
    for r in gpt_rows:
        assert float(r["tokens_per_s"]) / float(r["faces_per_s"]) <= d + 1 / faces[0] + 1e-9
    from meshgpt_model.train import loop
    from meshgpt_model.train.config import train_config
    from meshgpt_model.train.gpt_run import MeshGPTRun, train_gpt

    monkeypatch.setattr(loop, "peak_flops", lambda device, precision: 1e9)
    cfg = train_config("gpt", "tiny", device="cpu", batch_size=2, max_steps=2, log_every=1)
    trainer = train_gpt(tokenized, runs[("autoencoder", "fp32")], tmp_path / "g", "tiny", cfg, progress=False, evaluate=False)
    run = MeshGPTRun.load(tmp_path / "g")
    n = sum(p.numel() for p in run.gpt.parameters() if p.requires_grad)
    c = run.gpt.config
    flops = 6 * n + 12 * c.n_layer * c.n_embd * c.context_length
    for row in trainer.result.metrics:
        assert row["mfu"] == pytest.approx(flops * row["tokens_per_s"] / 1e9)
