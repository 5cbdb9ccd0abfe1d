"""bench/gpu_check.sh --quick runs on the CPU and prints one complete JSON (so the device script
cannot rot before a GPU is there)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("torch_geometric")

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_gpu_check_quick_prints_and_writes_one_json(tmp_path):
    env = {**os.environ, "PYTHON": sys.executable, "OUT": str(tmp_path)}
    r = subprocess.run(["bash", str(ROOT / "bench" / "gpu_check.sh"), "--quick", "--skip-compile", "--device", "cpu"],
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads(r.stdout.strip().splitlines()[-1])
    assert report == json.loads((tmp_path / "gpu_check.json").read_text())
    assert report["errors"] == [], {k: report[k] for k in report["errors"]}
    assert report["env"]["torch"].split("+")[0] and report["env"]["device"] == "cpu"
    ae = report["autoencoder"]
    assert ae["bf16"]["faces_per_s"] > 0 and ae["loss_relative_difference"] < 0.05
    gpt = report["gpt"]
    assert gpt["eager"]["tokens_per_s"] > 0 and gpt["eager"]["mfu"] is None and "mfu_note" in gpt
    assert gpt["compiled"] == {"skipped": "--skip-compile"}
    hier = report["gpt_hierarchical"]
    assert hier["fine_layers"] == 2 and hier["eager"]["tokens_per_s"] > 0
    assert hier["flops_per_token"] < gpt["flops_per_token"]
    assert report["sampling"]["batch_32"]["tokens"] > report["sampling"]["batch_1"]["tokens"]
    half = report["sampling"]["bf16_weights"]  # sample --precision bf16's loading: half the weights
    assert half["batch_32"]["tokens"] > half["batch_1"]["tokens"] > 0
    assert half["weights_mb"] == pytest.approx(report["sampling"]["weights_mb"] / 2, rel=0.01)
    assert set(report["chamfer"]["metrics_cpu"]) == {"mmd", "cov", "1nna"}
    assert report["ddp"]["backend"] == "gloo" and report["ddp"]["all_reduce"] == 1.0
    assert report["resume"]["bitwise_equal"] and report["resume"]["same_keys"]
    syncs = report["syncs"]  # counted through the Trainer; the targets are tests/model/test_syncs.py's
    assert syncs["autoencoder"]["per_step"] <= 4 and syncs["gpt"]["per_step"] <= 4
    assert syncs["autoencoder"]["library_per_step"] > 0  # the library's own, reported apart
