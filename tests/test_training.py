"""Training machinery: exact resume, metrics, safetensors checkpoints, DDP on CPU (gloo)."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from meshgpt_model.data import MeshTokenDataset, collate_meshes  # noqa: E402
from meshgpt_model.training import TrainConfig, Trainer, epoch_indices, Dist  # noqa: E402
from train_helpers import CoordinateModel  # noqa: E402

TESTS = Path(__file__).parent


def train(tokenized, out, max_steps, resume=False, **overrides):
    settings = dict(batch_size=2, grad_accum=2, lr=1e-2, checkpoint_every=1000, log_every=1, device="cpu")
    config = TrainConfig(max_steps=max_steps, **{**settings, **overrides})
    torch.manual_seed(0)  # the same initial weights for every run
    trainer = Trainer(CoordinateModel(), {"name": "coordinate"}, MeshTokenDataset(tokenized, augment=True),
                      collate_meshes, out, config, progress=False)
    if resume:
        assert trainer.resume()
    result = trainer.train()
    return trainer, result


def test_resume_continues_exactly(tokenized, tmp_path):
    straight, _ = train(tokenized, tmp_path / "a", 8)
    train(tokenized, tmp_path / "b", 4)
    resumed, _ = train(tokenized, tmp_path / "b", 8, resume=True)
    for (name, p), q in zip(straight.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(p, q), name
    assert resumed.step == 8
    assert straight.optimizer.state_dict()["state"][0]["step"] == resumed.optimizer.state_dict()["state"][0]["step"]


def test_checkpoint_is_safetensors_and_json(tokenized, tmp_path):
    trainer, result = train(tokenized, tmp_path / "run", 3)
    ckpt = tmp_path / "run" / "checkpoint"
    assert {p.name for p in ckpt.iterdir()} == {"model.safetensors", "config.json", "optimizer.safetensors", "trainer.json"}
    assert json.loads((ckpt / "config.json").read_text()) == {"name": "coordinate"}
    from safetensors.torch import load_file

    weights = load_file(str(ckpt / "model.safetensors"))
    assert all(torch.equal(weights[k], v) for k, v in trainer.model.state_dict().items())
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3]
    assert {"loss", "triangle_accuracy", "lr"} <= set(rows[0])
    assert len(result.metrics) == 3


def test_resume_refuses_other_settings(tokenized, tmp_path):
    train(tokenized, tmp_path / "run", 2)
    with pytest.raises(RuntimeError, match="other training settings"):
        train(tokenized, tmp_path / "run", 4, resume=True, lr=5e-3)


def test_learning_happens(tokenized, tmp_path):
    _, result = train(tokenized, tmp_path / "run", 30)
    first = sum(r["loss"] for r in result.metrics[:5]) / 5
    last = sum(r["loss"] for r in result.metrics[-5:]) / 5
    assert last < 0.7 * first


def test_epoch_order_is_a_partition_across_ranks():
    a = epoch_indices(11, 0, 3, Dist(0, 2))
    b = epoch_indices(11, 0, 3, Dist(1, 2))
    assert len(a) == len(b) == 5 and not set(a) & set(b)
    assert list(epoch_indices(11, 0, 3, Dist())) != list(epoch_indices(11, 0, 4, Dist()))


DDP_SCRIPT = '''
import hashlib, sys, torch
sys.path.insert(0, {tests!r})
from meshgpt_model.data import MeshTokenDataset, collate_meshes
from meshgpt_model.training import TrainConfig, Trainer
from train_helpers import CoordinateModel
out = sys.argv[2]
config = TrainConfig(max_steps=3, batch_size=2, grad_accum=2, lr=1e-2, log_every=1, device="cpu")
torch.manual_seed(0)
trainer = Trainer(CoordinateModel(), {{"name": "coordinate"}}, MeshTokenDataset(sys.argv[1], augment=True),
                  collate_meshes, out, config, progress=False)
trainer.train()
h = hashlib.sha256(b"".join(p.detach().numpy().tobytes() for p in trainer.model.parameters())).hexdigest()
open(f"{{out}}/rank{{trainer.dist.rank}}.sha", "w").write(h)
'''


def test_ddp_on_cpu_with_two_processes(tokenized, tmp_path):
    script = tmp_path / "ddp.py"
    script.write_text(DDP_SCRIPT.format(tests=str(TESTS)))
    out = tmp_path / "run"
    out.mkdir()
    torchrun = Path(sys.executable).parent / "torchrun"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [str(torchrun), "--standalone", "--nproc_per_node=2", str(script), str(tokenized), str(out)],
        capture_output=True, text=True, timeout=300, env=env,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (out / "rank0.sha").read_text() == (out / "rank1.sha").read_text()  # replicas in sync
    assert (out / "checkpoint" / "model.safetensors").is_file()
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3]  # rank 0 alone writes metrics


def test_plot_run(tokenized, tmp_path):
    from PIL import Image
    from typer.testing import CliRunner

    from meshgpt_model.cli import app

    train(tokenized, tmp_path / "run", 4)
    r = CliRunner().invoke(app, ["plot", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    with Image.open(tmp_path / "run" / "curves.png") as im:
        assert im.size[0] > 500
    r = CliRunner().invoke(app, ["plot", str(tmp_path)])
    assert r.exit_code == 2 and "metrics.csv" in r.output
