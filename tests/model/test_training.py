"""Training machinery: exact resume, metrics, safetensors checkpoints, DDP on CPU (gloo)."""

import csv
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from meshgpt_model.train.data import MeshTokenDataset, collate_meshes  # noqa: E402
from meshgpt_model.train.config import TrainConfig  # noqa: E402
from meshgpt_model.train.device import Dist  # noqa: E402
from meshgpt_model.train.loop import Trainer, epoch_indices  # noqa: E402
from train_helpers import CoordinateModel  # noqa: E402

TESTS = Path(__file__).resolve().parents[1]  # faults.py, train_helpers.py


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
from meshgpt_model.train.data import MeshTokenDataset, collate_meshes
from meshgpt_model.train.loop import TrainConfig, Trainer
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


@pytest.mark.slow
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


# -- run length: time limit, signals, epochs; periodic evaluation ------------------------------------


class SlowModel(CoordinateModel):
    """CoordinateModel whose forward takes at least ``seconds`` (a stand-in for a big model)."""

    def __init__(self, seconds: float = 0.03):
        super().__init__()
        self.seconds = seconds

    def forward(self, batch):
        import time

        time.sleep(self.seconds)
        return super().forward(batch)


class SignalAtCall(CoordinateModel):
    """Sends ``signum`` to this process from its ``at``-th forward (a Ctrl-C / pre-emption)."""

    def __init__(self, signum, at: int):
        super().__init__()
        self.signum, self.at, self.calls = signum, at, 0

    def forward(self, batch):
        self.calls += 1
        if self.calls == self.at:
            os.kill(os.getpid(), self.signum)
        return super().forward(batch)


def make_trainer(model, tokenized, out, evaluator=None, resume=False, **overrides):
    """A Trainer on the un-augmented meshes (fast), weights from seed 0; ``model``: a factory
    (None: CoordinateModel)."""
    settings = dict(batch_size=2, grad_accum=2, lr=1e-2, checkpoint_every=1000, log_every=1, device="cpu")
    config = TrainConfig(**{"max_steps": 8, **settings, **overrides})
    torch.manual_seed(0)
    model = (model or CoordinateModel)()  # a factory: built after the seed, same initial weights
    trainer = Trainer(model, {"name": "coordinate"}, MeshTokenDataset(tokenized), collate_meshes, out,
                      config, progress=False, evaluator=evaluator)
    if resume:
        assert trainer.resume()
    return trainer


def assert_same_weights(a, b):
    for (name, p), q in zip(a.model.state_dict().items(), b.model.state_dict().values()):
        assert torch.equal(p, q), name


def test_time_limit_stops_writes_a_checkpoint_and_resumes_exactly(tokenized, tmp_path):
    straight = make_trainer(None, tokenized, tmp_path / "a")
    straight.train()
    # Each step takes >= 2 x 50 ms; 0.25 s leaves room for one to three steps of eight.
    limited = make_trainer(lambda: SlowModel(0.05), tokenized, tmp_path / "b", time_limit=0.25 / 60)
    result = limited.train()
    assert result.stopped == "time_limit" and 1 <= result.step < 8
    saved = json.loads((tmp_path / "b" / "checkpoint" / "trainer.json").read_text())
    assert saved["step"] == result.step
    resumed = make_trainer(None, tokenized, tmp_path / "b", resume=True)  # no limit now: to the end
    final = resumed.train()
    assert final.stopped == "max_steps" and resumed.step == 8
    assert_same_weights(straight, resumed)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_signal_finishes_the_step_and_writes_a_checkpoint(tokenized, tmp_path, signum):
    trainer = make_trainer(lambda: SignalAtCall(signum, at=3), tokenized, tmp_path / "run", max_steps=100,
                           checkpoint_every=50)  # no regular checkpoint before the signal
    previous = signal.getsignal(signum)
    result = trainer.train()
    assert result.signal == signum and result.stopped == f"signal {signal.Signals(signum).name}"
    assert result.step == 2  # forward 3 is in step 2 (2 micro-batches per step): that step completes
    assert json.loads((tmp_path / "run" / "checkpoint" / "trainer.json").read_text())["step"] == 2
    assert signal.getsignal(signum) == previous  # handlers restored
    straight = make_trainer(None, tokenized, tmp_path / "straight", max_steps=4)
    straight.train()
    resumed = make_trainer(None, tokenized, tmp_path / "run", resume=True, max_steps=4, checkpoint_every=50)
    resumed.train()
    assert_same_weights(straight, resumed)


def test_epochs_set_the_step_count(tokenized, tmp_path):
    trainer = make_trainer(None, tokenized, tmp_path / "run", epochs=3, max_steps=1)
    n = len(trainer.dataset)
    assert trainer.total_steps == -(-3 * (n // 2) // 2)  # ceil(epochs x micro-batches / grad_accum)
    result = trainer.train()
    assert result.step == trainer.total_steps and result.stopped == "max_steps"


class CountingEvaluator:
    """Records when it ran and in which mode; draws from the torch RNG (which must not leak into
    training) and returns a figure that changes with the weights."""

    fields = ["test_weight_sum", "test_calls"]

    def __init__(self):
        self.steps, self.modes = [], []

    def __call__(self, model):
        self.modes.append(model.training)
        torch.rand(100)
        self.steps.append(len(self.steps))
        return {"test_weight_sum": float(sum(p.sum() for p in model.parameters())), "test_calls": len(self.steps)}


def test_eval_every_writes_curves_and_leaves_training_unchanged(tokenized, tmp_path):
    plain = make_trainer(None, tokenized, tmp_path / "plain", max_steps=7)
    plain.train()
    evaluator = CountingEvaluator()
    trainer = make_trainer(None, tokenized, tmp_path / "eval", evaluator, max_steps=7, eval_every=3)
    result = trainer.train()
    assert evaluator.modes == [False, False, False]  # steps 3, 6 and the end (7), in eval mode
    assert trainer.model.training
    rows = list(csv.DictReader(open(tmp_path / "eval" / "metrics.csv")))
    assert [int(r["step"]) for r in rows] == list(range(1, 8))  # one row per step, eval merged in
    assert [float(r["test_calls"] or 0) for r in rows] == [0, 0, 1, 0, 0, 2, 3]
    assert {"loss", "triangle_accuracy", "test_weight_sum"} <= set(rows[0])
    final_sum = float(sum(p.sum() for p in trainer.model.parameters()))
    assert result.final["test_weight_sum"] == pytest.approx(final_sum)
    assert_same_weights(plain, trainer)  # evaluation changed nothing in training


def test_workers_give_the_same_run_and_resume_exactly(tokenized, tmp_path):
    """--workers 2 (DataLoader processes, per-item seeds) trains exactly as the main-process
    loader, across an epoch boundary, and a resume with workers continues exactly."""
    straight, _ = train(tokenized, tmp_path / "a", 6)
    workers, _ = train(tokenized, tmp_path / "w", 6, num_workers=2)
    train(tokenized, tmp_path / "r", 3, num_workers=2)
    resumed, _ = train(tokenized, tmp_path / "r", 6, resume=True, num_workers=1)  # workers may change on resume
    assert straight.epoch >= 1  # the runs crossed an epoch boundary
    for name, p in straight.model.state_dict().items():
        assert torch.equal(p, workers.model.state_dict()[name]), name
        assert torch.equal(p, resumed.model.state_dict()[name]), name
    assert (straight.epoch, straight.offset) == (workers.epoch, workers.offset) == (resumed.epoch, resumed.offset)


def test_resuming_a_finished_run_keeps_the_metric_columns(tokenized, tmp_path):
    make_trainer(None, tokenized, tmp_path / "run", CountingEvaluator(), max_steps=2).train()
    again = make_trainer(None, tokenized, tmp_path / "run", CountingEvaluator(), resume=True, max_steps=2)
    result = again.train()  # nothing left to train: only the final evaluation
    assert result.step == 2 and result.final["test_calls"] == 1
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert [r["step"] for r in rows] == ["1", "2", "2"]
    assert rows[-1]["loss"] == "" and float(rows[-1]["test_calls"]) == 1.0  # under its own header


def test_resume_on_another_world_size_is_refused(tokenized, tmp_path):
    # The data offset is per rank: resuming a 2-process run in one process (or the reverse)
    # would skip or repeat items, so it is refused with what to do.
    make_trainer(None, tokenized, tmp_path / "run", max_steps=2).train()
    state_file = tmp_path / "run" / "checkpoint" / "trainer.json"
    state = json.loads(state_file.read_text())
    assert state["world_size"] == 1
    assert make_trainer(None, tokenized, tmp_path / "run", resume=True).step == 2  # the same world: fine
    state_file.write_text(json.dumps({**state, "world_size": 2}))
    with pytest.raises(RuntimeError, match=r"written by 2 training processes and this run has 1: .*"
                                           r"resume with 2 \(torchrun --nproc-per-node 2\)"):
        make_trainer(None, tokenized, tmp_path / "run", resume=True)


DDP_RESUME_SCRIPT = '''
import hashlib, json, sys, torch
import torch.distributed as td
sys.path.insert(0, {tests!r})
from meshgpt_model.train.data import MeshTokenDataset, collate_meshes
from meshgpt_model.train.loop import TrainConfig, Trainer
from train_helpers import CoordinateModel


class Recording(CoordinateModel):
    """Records each micro-batch's loss as this rank computed it."""

    seen = []

    def forward(self, batch):
        out = super().forward(batch)
        self.seen.append(float(out["loss"]))
        return out


data, out, steps, resume = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4] == "resume"
config = TrainConfig(max_steps=steps, batch_size=2, grad_accum=2, lr=1e-2, log_every=2, checkpoint_every=2,
                     device="cpu")
torch.manual_seed(0)
model = Recording()
trainer = Trainer(model, {{"name": "coordinate"}}, MeshTokenDataset(data, augment=True), collate_meshes, out, config,
                  progress=False)
if resume:
    assert trainer.resume()
trainer.train()
rank = trainer.dist.rank
local = [(a + b) / 2 for a, b in zip(model.seen[::2], model.seen[1::2])]  # this rank's loss per step
everyone = [None] * trainer.dist.world
td.all_gather_object(everyone, local)
h = hashlib.sha256(b"".join(p.detach().numpy().tobytes() for p in trainer.model.parameters())).hexdigest()
json.dump({{"reported": [r["loss"] for r in trainer.result.metrics], "local": everyone, "sha": h,
           "rng": hashlib.sha256(torch.get_rng_state().numpy().tobytes()).hexdigest()}},
          open(f"{{out}}/rank{{rank}}.json", "w"))
'''


def _torchrun(script, *args, nproc=2):
    torchrun = Path(sys.executable).parent / "torchrun"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([str(torchrun), "--standalone", f"--nproc_per_node={nproc}", str(script), *map(str, args)],
                          capture_output=True, text=True, timeout=300, env=env)


@pytest.mark.slow
def test_ddp_metrics_are_averaged_and_each_rank_resumes_its_own_random_streams(tokenized, tmp_path):
    """Two processes with gloo: the logged loss is the mean over the ranks (each holds its shard
    of the batch); every rank's random-number states are saved and restored (the model's dropout
    draws from them), so 2 + 2 resumed steps give every rank the weights and streams of 4 straight."""
    script = tmp_path / "ddp_resume.py"
    script.write_text(DDP_RESUME_SCRIPT.format(tests=str(TESTS)))
    straight, split = tmp_path / "straight", tmp_path / "split"
    for out, steps, mode in ((straight, 4, "fresh"), (split, 2, "fresh"), (split, 4, "resume")):
        out.mkdir(exist_ok=True)
        proc = _torchrun(script, tokenized, out, steps, mode)
        assert proc.returncode == 0, proc.stderr[-3000:]
        if out == straight:
            ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1)]
            assert ranks[0]["local"][0] != ranks[0]["local"][1]  # the shards differ ...
            mean = [(a + b) / 2 for a, b in zip(*ranks[0]["local"])]
            for r in ranks:  # ... and both ranks report their mean
                assert r["reported"] == pytest.approx(mean, rel=1e-5)
            logged = [float(row["loss"]) for row in csv.DictReader(open(out / "metrics.csv"))]
            assert logged == pytest.approx(mean[1::2], rel=1e-5)  # rows every 2 steps (log_every)
            state = json.loads((out / "checkpoint" / "trainer.json").read_text())
            assert len(state["rng_ranks"]) == 2
    a = [json.loads((straight / f"rank{r}.json").read_text()) for r in (0, 1)]
    b = [json.loads((split / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert a[0]["rng"] != a[1]["rng"]  # the ranks' streams are their own
    for r in (0, 1):
        assert b[r]["sha"] == a[r]["sha"] and b[r]["rng"] == a[r]["rng"]
        resumed = [v for rank in b[r]["local"] for v in rank]  # steps 3 and 4 of every rank
        assert resumed == pytest.approx([v for rank in a[r]["local"] for v in rank[2:]], rel=1e-6)


@pytest.mark.slow
def test_ddp_refuses_a_checkpoint_of_one_process(tokenized, tmp_path):
    out = tmp_path / "run"
    make_trainer(None, tokenized, out, max_steps=2, batch_size=2, grad_accum=2, lr=1e-2, log_every=2,
                 checkpoint_every=2).train()
    script = tmp_path / "ddp_resume.py"
    script.write_text(DDP_RESUME_SCRIPT.format(tests=str(TESTS)))
    proc = _torchrun(script, tokenized, out, 4, "resume")
    assert proc.returncode != 0
    assert "written by 1 training process and this run has 2" in proc.stderr
