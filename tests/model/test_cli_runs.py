"""Training runs are protected and tell the user what they do: ``train`` refuses an --out that
holds a run unless --resume or --overwrite, metrics.csv never mixes two runs, wrong kinds of run
are answered before torch loads, progress goes to stderr with an ETA from the real stopping rule,
and --time-limit alone is the run's length with a schedule defined over the clock."""

import csv
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from meshgpt_model.nn.autoencoder import CHECKPOINT_FORMAT  # noqa: E402
from meshgpt_model.nn.gpt import CHECKPOINT_FORMAT as GPT_FORMAT  # noqa: E402
from meshgpt_model.train.gpt_run import RUN_FORMAT  # noqa: E402
from meshgpt_model.train.config import TrainConfig  # noqa: E402
from meshgpt_model.train.loop import ScheduleError  # noqa: E402
from meshgpt_model.train.metrics_log import metric_text  # noqa: E402
from meshgpt_model.train.optim import lr_factor  # noqa: E402
from meshgpt_model.train.runs import KINDS, RUN_FILES  # noqa: E402
from test_training import SignalAtCall, SlowModel, make_trainer  # noqa: E402

BIN = Path(sys.executable).parent
#: A tiny, fast autoencoder run through the CLI (no evaluation: the steps are what is tested).
FAST = ["--batch-size", "2", "--grad-accum", "1", "--device", "cpu", "--log-every", "1", "--no-evaluate",
        "--warmup-steps", "0"]


def cli(*args, timeout=300, env=None):
    program, *rest = args
    return subprocess.run([str(BIN / program), *map(str, rest)], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})


def steps(run: Path) -> list[int]:
    return [int(r["step"]) for r in csv.DictReader(open(run / "metrics.csv"))]


def seconds(text: str) -> int:
    """Seconds of a progress duration: ``9s``, ``4m12s``, ``2h05m``."""
    h, m, s = (re.search(rf"(\d+){u}", text) for u in "hms")
    return sum(int(x[1]) * k for x, k in ((h, 3600), (m, 60), (s, 1)) if x)


def fake_run(folder: Path, fmt: str, step: int = 3) -> Path:
    """A run directory whose checkpoint names ``fmt`` (the kind checks read JSON only)."""
    (folder / "checkpoint").mkdir(parents=True)
    (folder / "checkpoint" / "config.json").write_text(json.dumps({"format": fmt, "version": 1}))
    (folder / "checkpoint" / "trainer.json").write_text(json.dumps({"step": step}))
    return folder


def test_the_kind_table_matches_the_writers():
    assert KINDS == {CHECKPOINT_FORMAT: "autoencoder", RUN_FORMAT: "gpt", GPT_FORMAT: "bare-gpt"}


@pytest.mark.slow
def test_a_run_is_refused_resumed_or_overwritten_and_its_metrics_never_mix(tokenized, tmp_path):
    run = tmp_path / "ow"
    r = cli("meshgpt-model", "train", "autoencoder", "--data", tokenized, "--out", run, "--max-steps", 3, *FAST)
    assert r.returncode == 0, r.stderr
    assert r.stdout == ""  # progress and the report are on stderr
    # vector-quantize-pytorch's k-means warning is one line of ours, once
    assert "k-means init received" not in r.stderr
    assert r.stderr.count("note: the codebook starts from k-means on fewer vertex vectors than codes") == 1
    before = (run / "metrics.csv").read_text()
    weights = (run / "checkpoint" / "model.safetensors").read_bytes()

    # the same command again, shorter: refused in one line, the run untouched
    r = cli("meshgpt-model", "train", "autoencoder", "--data", tokenized, "--out", run, "--max-steps", 2, *FAST)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        f"error: {run} already holds an autoencoder run at step 3; pass --resume to continue it, --overwrite to "
        "replace it, or choose another --out"]
    assert (run / "metrics.csv").read_text() == before
    assert (run / "checkpoint" / "model.safetensors").read_bytes() == weights

    # a crashed run logged step 4 after its last checkpoint (3): --resume trains step 4 again, once
    with open(run / "metrics.csv", "a") as f:
        f.write("4," + ",".join([""] * (len(before.splitlines()[0].split(",")) - 1)) + "\n")
    r = cli("meshgpt-model", "train", "autoencoder", "--data", tokenized, "--out", run, "--max-steps", 5, "--resume", *FAST)
    assert r.returncode == 0, r.stderr
    assert steps(run) == [1, 2, 3, 4, 5]

    # --overwrite starts again: only the new run's rows, a new checkpoint
    r = cli("meshgpt-model", "train", "autoencoder", "--data", tokenized, "--out", run, "--max-steps", 2, "--overwrite", *FAST)
    assert r.returncode == 0, r.stderr
    assert steps(run) == [1, 2]
    assert json.loads((run / "checkpoint" / "trainer.json").read_text())["step"] == 2

    # metrics.csv: numbers short and exact enough (no 0.0009000000000000001)
    rows = list(csv.reader(open(run / "metrics.csv")))[1:]
    cells = [c for row in rows for c in row if c]
    assert all(len(c.lstrip("-").replace(".", "").replace("e", "").replace("+", "")) <= 12 for c in cells), cells

    r = cli("meshgpt-model", "train", "autoencoder", "--data", tokenized, "--out", run, "--resume", "--overwrite", *FAST)
    assert r.returncode == 2 and "not both" in r.stderr


def test_metric_text_is_short_and_round_trips_to_7_digits():
    assert metric_text(0.0009000000000000001) == "0.0009"
    assert metric_text(0.00026000000000000003) == "0.00026"
    assert metric_text(4.939751148223877) == "4.939751"
    assert metric_text(12) == 12 and metric_text("") == "" and metric_text(float("nan")) == "nan"
    assert float(metric_text(123456.789)) == pytest.approx(123456.789, rel=1e-7)


def test_wrong_kinds_of_run_say_what_they_are_and_what_is_needed(tokenized, tmp_path):
    ae = fake_run(tmp_path / "runs" / "ae", CHECKPOINT_FORMAT)
    gpt = fake_run(tmp_path / "runs" / "gpt", RUN_FORMAT)
    cases = [
        (["sample", ae, "--out", tmp_path / "s"],
         f"error: {ae} is an autoencoder run; sample needs a GPT run (train one on its codes with "
         f"`meshgpt-model train gpt --data DATA --autoencoder {ae} --out runs/gpt`, then run `sample runs/gpt`)"),
        (["complete", ae, "--partial", tokenized / "index.json", "--out", tmp_path / "c"], "is an autoencoder run; complete needs a GPT run"),
        (["evaluate", "autoencoder", gpt, "--data", tokenized], f"error: {gpt} is a GPT run; evaluate autoencoder needs an autoencoder run"),
        (["reconstruct", gpt, "--data", tokenized, "--out", tmp_path / "r"], "reconstruct needs an autoencoder run"),
        (["train", "gpt", "--data", tokenized, "--autoencoder", gpt, "--out", tmp_path / "g"],
         "is a GPT run; train gpt --autoencoder needs an autoencoder run"),
        (["train", "gpt", "--data", tokenized, "--autoencoder", ae, "--out", ae, "--resume"],
         f"error: --resume: {ae} is an autoencoder run; train gpt --resume continues a GPT run"),
        (["sample", tmp_path, "--out", tmp_path / "s"], "holds no trained model"),
    ]
    for args, expected in cases:
        r = cli("meshgpt-model", *args)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and expected in lines[0], (args, r.stderr)
    assert not (tmp_path / "s").exists() and not (tmp_path / "g").exists()


@pytest.mark.slow
def test_time_limit_alone_trains_until_the_limit_with_progress_lines_on_stderr(tokenized, tmp_path):
    run = tmp_path / "timed"
    # 0.25 minutes = 15 s of wall clock from the start of training; no step cap (the old default
    # would have stopped at 1000 steps, the tiny preset does ~3 steps/s here at most)
    r = cli("meshgpt-model", "train", "autoencoder", "--data", tokenized, "--out", run, "--time-limit", 0.25,
            "--progress-every", 2, *FAST, "--checkpoint-every", 10000)
    assert r.returncode == 0, r.stderr
    assert r.stdout == ""
    lines = r.stderr.splitlines()
    progress = [x for x in lines if x.startswith("train: step")]
    assert len(progress) >= 4, r.stderr  # a line every 2 s without a terminal
    timed = [x for x in progress if "(--time-limit 0.25)" in x]
    assert timed, progress
    for line in timed:  # the ETA is the time left of the limit: it and the time so far add up to 15 s
        eta, so_far = re.search(r"eta (\S+) \(--time-limit 0.25\) \[(\S+)\]$", line).groups()
        assert 13 <= seconds(eta) + seconds(so_far) <= 16, line
    assert not any("/1,000" in x for x in progress)  # no hidden step cap
    assert any("its --time-limit of 0.25 minutes" in x for x in lines), lines
    assert not any("--resume" in x for x in lines)  # the run is complete
    saved = json.loads((run / "checkpoint" / "trainer.json").read_text())
    assert 10 <= saved["trained_seconds"] <= 16 and saved["train_config"]["max_steps"] == 0


def test_time_budget_cosine_decays_over_the_clock_and_resumes_with_what_is_left(tokenized, tmp_path):
    limit = 3.0  # seconds; each step of the resumed run takes >= 2 x 40 ms
    cfg = dict(max_steps=0, time_limit=limit / 60, schedule="cosine", lr=1e-2, min_lr=1e-3, warmup_steps=0)
    stopped = make_trainer(lambda: SignalAtCall(signal.SIGINT, at=5), tokenized, tmp_path / "run", **cfg)
    result = stopped.train()  # Ctrl-C in step 3: a checkpoint, exit path 130
    assert result.signal == signal.SIGINT
    first = json.loads((tmp_path / "run" / "checkpoint" / "trainer.json").read_text())
    assert 0 < first["trained_seconds"] < limit
    resumed = make_trainer(lambda: SlowModel(0.04), tokenized, tmp_path / "run", resume=True, **cfg)
    result = resumed.train()
    assert result.stopped == "time_limit"
    # the budget in all, not per invocation: stopped when one more step would have ended past it
    assert resumed.trained_seconds <= limit + 0.3 < resumed.trained_seconds + resumed.last_step_seconds + 0.3
    assert resumed.trained_seconds > first["trained_seconds"]
    lrs = [float(r["lr"]) for r in csv.DictReader(open(tmp_path / "run" / "metrics.csv"))]
    assert lrs == sorted(lrs, reverse=True)  # the cosine continued where it was, never jumped back
    assert lrs[0] > 8e-3 and lrs[-1] < 3e-3  # from near --lr to near --min-lr over the clock
    again = make_trainer(None, tokenized, tmp_path / "run", resume=True, **cfg).train()
    assert again.stopped == "time_limit" and again.step == resumed.step  # the budget is spent: nothing to train


def test_lr_factor_over_the_clock():
    cfg = TrainConfig(max_steps=0, time_limit=1.0, schedule="cosine", lr=1.0, min_lr=0.0, warmup_steps=10)
    assert lr_factor(4, cfg, seconds=30.0) == pytest.approx(0.5)  # warm-up counts steps
    assert lr_factor(20, cfg, seconds=6.0, warm_end=6.0) == pytest.approx(1.0)
    assert lr_factor(20, cfg, seconds=33.0, warm_end=6.0) == pytest.approx(0.5)  # half-way from warm-up end to 60 s
    assert lr_factor(20, cfg, seconds=70.0, warm_end=6.0) == pytest.approx(0.0)
    assert cfg.time_budget and not TrainConfig(max_steps=5, time_limit=1.0).time_budget
    with pytest.raises(ValueError, match="needs a length"):
        TrainConfig(max_steps=0)


def test_a_warm_up_that_cannot_end_in_the_budget_is_refused_after_three_steps(tokenized, tmp_path):
    out = tmp_path / "warm"
    trainer = make_trainer(lambda: SlowModel(0.03), tokenized, out, max_steps=0, time_limit=2 / 60,
                           schedule="cosine", warmup_steps=1000, log_every=1)
    with pytest.raises(ScheduleError, match=r"warm-up lasts 1000 steps.*past --time-limit.*shorter --warmup-steps"):
        trainer.train()
    assert trainer.step == 3
    assert not any((out / name).exists() for name in RUN_FILES)  # the refused fresh run left nothing behind
    constant = make_trainer(lambda: SlowModel(0.03), tokenized, tmp_path / "const", max_steps=0, time_limit=0.5 / 60,
                            warmup_steps=1000)
    assert constant.train().stopped == "time_limit"  # a constant schedule only warns


def test_mistakes_are_answered_before_torch_loads(tokenized, tmp_path):
    """The checks that need no model run before the heavy imports (bench/cli_latency.py times them)."""
    ae = fake_run(tmp_path / "ae", CHECKPOINT_FORMAT)
    script = f"""
import sys
from meshgpt_model.cli import app
cases = [
    ["sample", {str(ae)!r}, "--out", {str(tmp_path / "s")!r}],
    ["train", "autoencoder", "--data", {str(tokenized)!r}, "--out", {str(ae)!r}],
    ["train", "autoencoder", "--data", {str(tokenized)!r}, "--out", "x", "--preset", "huge"],
    ["train", "autoencoder", "--data", {str(tokenized)!r}, "--out", "x", "--device", "tpu"],
]
for args in cases:
    try:
        app(args, prog_name="meshgpt-model")
    except SystemExit as e:
        assert e.code == 2, (args, e.code)
print("torch" in sys.modules, "torch_geometric" in sys.modules, "bpy" in sys.modules)
"""
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["False", "False", "False"]
