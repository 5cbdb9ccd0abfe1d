"""meshgpt-model train/evaluate autoencoder, reconstruct and encode, through the CLI."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torch_geometric")

from typer.testing import CliRunner  # noqa: E402

from meshgpt_data.formats.tokenized import TokenizedDataset  # noqa: E402
from meshgpt_model.cli import app  # noqa: E402
from meshgpt_model.nn.autoencoder import MeshAutoencoder  # noqa: E402
from meshgpt_data.mesh.structure import soup_to_mesh  # noqa: E402
from meshgpt_model.train.autoencoder_run import read_codes  # noqa: E402

runner = CliRunner()


@pytest.fixture(scope="module")
def run(tokenized, tmp_path_factory):
    out = tmp_path_factory.mktemp("ae") / "run"
    args = ["train", "autoencoder", "--data", str(tokenized), "--out", str(out), "--preset", "tiny",
            "--max-steps", "6", "--batch-size", "2", "--grad-accum", "1", "--lr", "1e-3",
            "--device", "cpu", "--log-every", "1", "--checkpoint-every", "3"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    return out


def test_train_writes_a_loadable_checkpoint_and_metrics(run):
    model = MeshAutoencoder.load(run / "checkpoint")
    assert model.config.codebook_size == MeshAutoencoder(model.config).config.codebook_size
    rows = (run / "metrics.csv").read_text().splitlines()
    assert len(rows) == 7 and "triangle_accuracy" in rows[0] and "commit_loss" in rows[0]
    assert json.loads((run / "checkpoint" / "trainer.json").read_text())["step"] == 6


def test_resume_extends_the_run(run, tokenized, tmp_path):
    import shutil

    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    args = ["train", "autoencoder", "--data", str(tokenized), "--out", str(copy), "--preset", "tiny",
            "--max-steps", "8", "--batch-size", "2", "--grad-accum", "1", "--lr", "1e-3",
            "--device", "cpu", "--log-every", "1", "--checkpoint-every", "3", "--resume"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert json.loads((copy / "checkpoint" / "trainer.json").read_text())["step"] == 8
    assert len((copy / "metrics.csv").read_text().splitlines()) == 9  # appended, header once


def test_evaluate_json(run, tokenized):
    r = runner.invoke(app, ["evaluate", "autoencoder", str(run), "--data", str(tokenized), "--split", "all", "--device", "cpu", "--json"])
    assert r.exit_code == 0, r.output
    result = json.loads(r.stdout)
    assert 0.0 <= result["triangle_accuracy"] <= result["coordinate_accuracy"] <= 1.0
    assert result["cross_entropy"] > 0 and result["meshes"] == len(TokenizedDataset(tokenized))
    assert result["faces"] == sum(len(m.faces) for m in TokenizedDataset(tokenized))


def test_reconstruct_and_encode(run, tokenized, tmp_path):
    r = runner.invoke(app, ["reconstruct", str(run), "--data", str(tokenized), "--out", str(tmp_path / "rec"), "--split", "all", "--limit", "3", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    records = [json.loads(x) for x in (tmp_path / "rec" / "manifest.jsonl").read_text().splitlines()]
    assert len(records) == 3
    for rec in records:
        assert (tmp_path / "rec" / f"{rec['id']}.orig.obj").is_file()
        text = (tmp_path / "rec" / f"{rec['id']}.recon.obj").read_text()
        assert text.count("\nf ") == rec["recon_faces"] <= rec["faces"]
    r = runner.invoke(app, ["encode", str(run), "--data", str(tokenized), "--out", str(tmp_path / "codes"), "--device", "cpu"])
    assert r.exit_code == 0, r.output
    codes = read_codes(tmp_path / "codes")
    tok = TokenizedDataset(tokenized)
    assert set(codes) == set(tok.model_ids)
    model = MeshAutoencoder.load(run / "checkpoint")
    for model_id, c in codes.items():
        assert c.shape == (len(tok[model_id].faces), model.config.codes_per_face)
        assert c.min() >= 0 and c.max() < model.config.codebook_size


def test_soup_to_mesh_merges_equal_bins():
    # two triangles sharing an edge, written as a soup of 6 corners; plus a degenerate face
    coords = np.array([[0, 0, 0, 10, 0, 0, 0, 10, 0], [10, 0, 0, 10, 10, 0, 0, 10, 0], [5, 5, 5, 5, 5, 5, 1, 2, 3]])
    v, f = soup_to_mesh(coords, 128)
    assert v.shape == (4, 3) and f.shape == (2, 3)


def test_errors_are_clear(tokenized, tmp_path):
    r = runner.invoke(app, ["evaluate", "autoencoder", str(tmp_path), "--data", str(tokenized)])
    assert r.exit_code == 2 and "holds no trained model" in r.output and "needs an autoencoder run" in r.output


RESUME_SCRIPT = """
import sys, torch
torch.set_num_threads(1)
from meshgpt_model.train.autoencoder_run import train_autoencoder
from meshgpt_model.train.loop import TrainConfig
steps, resume = int(sys.argv[3]), sys.argv[4] == "resume"
config = TrainConfig(max_steps=steps, batch_size=2, grad_accum=2, lr=1e-3, device="cpu", log_every=1, checkpoint_every=100)
train_autoencoder(sys.argv[1], sys.argv[2], "tiny", config, resume=resume, progress=False)
"""


@pytest.mark.slow
def test_autoencoder_resume_is_exact(tokenized, tmp_path):
    """Stochastic code sampling, EMA buffers, k-means state, optimizer and data order all resume:
    4 steps straight equal 2 steps, then a resumed run to 4, bit for bit. Each run is a fresh
    single-threaded process (in a process that ran other work, MKL can take other code paths
    and round differently in the last bit, which the discrete code choices then amplify)."""
    import subprocess
    import sys

    from safetensors.torch import load_file

    script = tmp_path / "resume.py"
    script.write_text(RESUME_SCRIPT)

    def run(out, steps, mode):
        proc = subprocess.run([sys.executable, str(script), str(tokenized), str(out), str(steps), mode],
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]

    run(tmp_path / "straight", 4, "new")
    run(tmp_path / "resumed", 2, "new")
    run(tmp_path / "resumed", 4, "resume")
    a = load_file(str(tmp_path / "straight" / "checkpoint" / "model.safetensors"))
    b = load_file(str(tmp_path / "resumed" / "checkpoint" / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


DDP_SCRIPT = """
import hashlib, sys, torch
from meshgpt_model.train.autoencoder_run import train_autoencoder
from meshgpt_model.train.loop import TrainConfig
config = TrainConfig(max_steps=2, batch_size=2, grad_accum=2, lr=1e-3, log_every=1, device="cpu")
trainer = train_autoencoder(sys.argv[1], sys.argv[2], "tiny", config, progress=False)
import json
state = trainer.model.state_dict()
params = {n for n, _ in trainer.model.named_parameters()}
digest = {k: hashlib.sha256(state[k].detach().numpy().tobytes()).hexdigest() for k in sorted(state)}
json.dump({"digest": digest, "params": sorted(params)}, open(f"{sys.argv[2]}/rank{trainer.dist.rank}.json", "w"))
"""


@pytest.mark.slow
def test_autoencoder_ddp_on_cpu(tokenized, tmp_path):
    """Two gloo processes: parameters and the EMA codebook (all-reduced statistics) stay identical
    across ranks; BatchNorm running statistics are per rank (DDP broadcasts rank 0's each step)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "ddp.py"
    script.write_text(DDP_SCRIPT)
    out = tmp_path / "run"
    torchrun = Path(sys.executable).parent / "torchrun"
    proc = subprocess.run([str(torchrun), "--standalone", "--nproc_per_node=2", str(script), str(tokenized), str(out)],
                          capture_output=True, text=True, timeout=300, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    import json as _json

    r0, r1 = (_json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1))
    differ = sorted(k for k in r0["digest"] if r0["digest"][k] != r1["digest"][k])
    assert not set(differ) & set(r0["params"])  # parameters in sync
    assert not [k for k in differ if "_codebook" in k], differ  # codebook statistics all-reduced
    assert all("running_" in k for k in differ), differ
    assert MeshAutoencoder.load(out / "checkpoint").config.codebook_size > 0


def test_train_reports_final_figures_and_refuses_steps_with_epochs(run, tokenized, tmp_path):
    import csv

    last = list(csv.DictReader(open(run / "metrics.csv")))[-1]
    assert int(last["step"]) == 6 and 0.0 <= float(last["train_triangle_accuracy"]) <= 1.0  # final evaluation
    r = runner.invoke(app, ["train", "autoencoder", "--data", str(tokenized), "--out", str(tmp_path / "x"),
                            "--max-steps", "2", "--epochs", "1", "--device", "cpu"])
    assert r.exit_code == 2 and "give --max-steps or --epochs, not both" in r.output
    assert not (tmp_path / "x").exists()


def test_train_by_epochs_with_eval_every(tokenized, tmp_path):
    import csv

    out = tmp_path / "run"
    r = runner.invoke(app, ["train", "autoencoder", "--data", str(tokenized), "--out", str(out), "--epochs", "1",
                            "--batch-size", "2", "--device", "cpu", "--log-every", "1", "--eval-every", "1", "--no-augment"])
    assert r.exit_code == 0, r.output
    n = len(TokenizedDataset(tokenized, split=["train", "pretrain"]))
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert [int(x["step"]) for x in rows] == list(range(1, n // 2 + 1))  # one epoch = n // 2 steps
    assert all(x["train_triangle_accuracy"] != "" for x in rows)  # evaluated every step
    assert "(max steps;" in r.stderr and "final: " in r.stderr and "train_triangle_accuracy" in r.stderr


def test_ablation_bench_prints_the_held_out_curve(tokenized, tmp_path):
    """bench/ae_ablation.py (docs/tiny_preset.md): a model field replaced, the
    held-out curve at every --eval-every, and the no-quantizer diagnostic really bypasses the
    codebook (no commitment loss)."""
    import csv
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    out = tmp_path / "abl"
    run = subprocess.run(
        [sys.executable, str(root / "bench" / "ae_ablation.py"), "--data", str(tokenized), "--out", str(out),
         "--steps", "4", "--eval-every", "2", "--threads", "1", "--batch-size", "2", "--no-quantizer", "--set", "codebook_size=64"],
        capture_output=True, text=True, timeout=300, cwd=root,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["steps"] == 4 and result["no_quantizer"] and result["options"] == {"codebook_size": 64}
    assert [row["step"] for row in result["curve"]] == [2.0, 4.0]
    assert all(0.0 <= row["test_coordinate_accuracy"] <= 1.0 for row in result["curve"])
    config = json.loads((out / "checkpoint" / "config.json").read_text())["config"]
    assert config["codebook_size"] == 64
    with open(out / "metrics.csv") as f:
        commit = [float(r["commit_loss"]) for r in csv.DictReader(f) if r.get("commit_loss")]
    assert commit and all(c == 0.0 for c in commit)


@pytest.mark.slow
def test_quantizer_residuals_bench_agrees_with_the_models_codes(run, tokenized):
    """bench/quantizer_residuals.py (docs/tiny_preset.md): its own nearest-code
    search (float64) leaves, after the last level, the residual the model's eval-mode quantizer
    leaves (code indices may differ: a barely trained codebook holds duplicate vectors)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    import torch

    from meshgpt_model.nn.autoencoder import MeshAutoencoder, corner_vertex_ids
    from meshgpt_model.train.data import MeshTokenDataset, collate_meshes

    root = Path(__file__).resolve().parents[2]
    out = run
    config = json.loads((out / "checkpoint" / "config.json").read_text())["config"]
    res = subprocess.run([sys.executable, str(root / "bench" / "quantizer_residuals.py"), str(out), "--data", str(tokenized)],
                         capture_output=True, text=True, timeout=300, cwd=root)
    assert res.returncode == 0, res.stderr[-2000:]
    report = json.loads(res.stdout.strip().splitlines()[-1])
    energy = report["residual_energy"]
    # The first level's codes were k-means-initialised on these features: they explain part of them.
    assert report["levels"] == len(energy) == config["rq_depth"] and 0.0 < energy[0] < 1.0
    assert all(0.0 <= e < 10.0 for e in energy)

    ae = MeshAutoencoder.load(out / "checkpoint")
    q = ae.quantizer
    train = MeshTokenDataset(tokenized, split="train")
    batch = ae._prepare(collate_meshes([train[i] for i in range(len(train))]))
    mask = batch["face_mask"]
    ids = corner_vertex_ids(batch)
    with torch.no_grad():
        corners = ae._encode(batch).reshape(-1, 3, q.dim)
        z, corner_to_vertex = q.vertex_means(corners, ids)  # (U, d)
        quantized, codes, _ = q(corners, ids)  # eval mode: nearest codes, z_hat per corner
    z_hat = torch.zeros_like(z).index_copy_(0, corner_to_vertex, quantized.reshape(-1, q.dim))  # (U, d)
    model_energy = float(((z - z_hat) ** 2).sum() / (z ** 2).sum())
    assert energy[-1] == pytest.approx(model_energy, rel=1e-3, abs=1e-5)
    assert report["corners"] == 3 * int(mask.sum()) == codes.shape[0] * 3
    assert 1 <= report["distinct_code_tuples"] <= report["corners"]


@pytest.mark.slow
def test_reconstruction_structure_bench_counts_what_evaluate_counts(run, tokenized):
    """bench/reconstruction_structure.py (docs/micro_benchmark.md): every mesh of the split scored
    once, and its faces decoded wrong add up to what `evaluate autoencoder` reports (1 - triangle
    accuracy, by an independent code path)."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    res = subprocess.run([sys.executable, str(root / "bench" / "reconstruction_structure.py"), str(run), "--data",
                          str(tokenized), "--split", "train"], capture_output=True, text=True, timeout=300, cwd=root)
    assert res.returncode == 0, res.stderr[-2000:]
    report = json.loads(res.stdout.strip().splitlines()[-1])
    train = TokenizedDataset(tokenized, split="train")
    assert report["meshes"] == len(train) == sum(report["reasons"].values())
    assert report["valid_share"] == report["reasons"].get("valid", 0) / len(train)
    r = runner.invoke(app, ["evaluate", "autoencoder", str(run), "--data", str(tokenized), "--split", "train",
                            "--device", "cpu", "--precision", "fp32", "--json"])
    assert r.exit_code == 0, r.output
    scored = json.loads(r.stdout)
    wrong = sum(int(k) * n for k, n in report["meshes_by_wrong_faces"].items())
    assert sum(report["meshes_by_wrong_faces"].values()) == len(train)
    assert wrong == round((1 - scored["triangle_accuracy"]) * scored["faces"])
