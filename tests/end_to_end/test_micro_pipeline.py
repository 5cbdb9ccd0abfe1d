"""pipelines/micro_meshgpt.sh end to end on a tiny budget: every stage, the two controls, the
summary's keys and the resume; the plumbing, not the targets (those are the benchmark's:
bench/micro_meshgpt.py, docs/micro_benchmark.md)."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_micro_pipeline_runs_resumes_and_summarises(tmp_path):
    out = tmp_path / "micro"
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
           "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}", "PYTHON": sys.executable,
           "COUNT": "5", "TEST_FRACTION": "0.4", "AE_STEPS": "3", "GPT_STEPS": "4", "COORD_MINUTES": "0.05",
           "NUM_SAMPLES": "2", "SAMPLE_ARGS": "--beam 0 --max-faces 8", "GRID_ROWS": "1", "BATCH_SIZE": "2",
           "TRAIN_ARGS": "--warmup-steps 2"}  # a warm-up that ends within the seconds of these budgets
    started = time.monotonic()
    r = subprocess.run(["bash", str(ROOT / "pipelines" / "micro_meshgpt.sh"), str(out)], env=env,
                       capture_output=True, text=True, timeout=1500)
    elapsed = time.monotonic() - started
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary == json.loads((out / "summary.json").read_text())
    # the keys the benchmark promises
    for key in ("ae_test_triangle_accuracy", "valid_share", "valid_share_cleaned", "manifold_edge_share_median", "soup_control", "cov", "mmd",
                "one_nna", "copy_share", "test_near_train_share", "seconds", "samples", "sample_faces_median",
                "test_faces_median", "coordinates", "targets", "controls", "machine"):
        assert key in summary, key
    assert summary["levels"] == 32 and summary["counts"]["test"] >= 1
    assert 0.0 <= summary["ae_test_triangle_accuracy"] <= 1.0
    # budgets in steps where given (AE_STEPS, GPT_STEPS), in minutes otherwise (COORD_MINUTES)
    assert summary["training_steps"]["ae"] == 3 and summary["training_steps"]["gpt_codes"] == 4
    assert summary["training_steps"]["gpt_coordinates"] >= 1
    for name in ("codes", "coordinates", "held_out", "soup"):
        m = summary["methods"][name]
        assert m["valid_share"] <= m["valid_share_cleaned"] <= 1.0, name  # the cleanup only forgives
    assert 0 < summary["seconds"] <= elapsed + 1 and summary["samples"] == 2  # the wall clock: the lanes overlap
    # the autoencoder and the coordinates GPT trained side by side, the latter with no autoencoder
    coords = json.loads((out / "gpt_coordinates" / "checkpoint" / "config.json").read_text())
    assert coords["autoencoder"] is None and coords["gpt"]["levels"] == 32
    # The negative control: soups with the learned-token samples' face counts, all invalid, so no
    # metric over valid samples, and every sample target missed.
    soup = summary["methods"]["soup"]
    assert soup["samples"] == 2 and soup["valid_share"] == 0.0 and soup["cov"] is None
    assert summary["controls"]["soup_misses_every_sample_target"]
    # The positive control: real held-out shapes, all valid.
    held = summary["methods"]["held_out"]
    assert held["valid_share"] == 1.0 and held["manifold_edge_share_median"] >= 0.95
    assert held["cov"] is not None
    # valid samples by decoded face count: every sample counted once, the valid ones as valid_share says
    for name in ("codes", "coordinates"):
        m = summary["methods"][name]
        rows = m["valid_by_faces"].values()
        assert sum(n for _, n in rows) == m["samples"] == 2
        assert sum(v for v, _ in rows) == round(m["valid_share"] * m["samples"])
    # the face limit: no tokenized model (nor any held-out control model) above 36 faces
    for data in (out / "tokenized", out / "control" / "tokenized"):
        info = json.loads(subprocess.run(["meshgpt-data", "info", str(data), "--json"], env=env, capture_output=True,
                                         text=True, check=True).stdout)
        assert info["config"]["max_faces"] == 36 and info["selected_faces_quantiles"]["1"] <= 36
    table = (out / "table.md").read_text()
    assert "Valid samples by decoded face count" in table
    assert "control: random triangle soups" in table and "control: held-out shapes" in table
    # a rerun skips every finished stage
    r2 = subprocess.run(["bash", str(ROOT / "pipelines" / "micro_meshgpt.sh"), str(out)], env=env,
                        capture_output=True, text=True, timeout=600)
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert r2.stderr.count("done before") == len(summary["stages_seconds"]) + 1  # + the summary itself
    # PEER=1 on the finished run: only the peer lane runs (meshgpt-pytorch on the same shards), the
    # summary gains its row, and the hour's wall clock leaves the peer's time out
    from test_peer import peer_python

    python = peer_python()
    if python is None:
        return
    peer_env = {**env, "PEER": "1", "PEER_PYTHON": str(python), "PEER_AE_MINUTES": "0.05", "PEER_GPT_MINUTES": "0.05"}
    r3 = subprocess.run(["bash", str(ROOT / "pipelines" / "micro_meshgpt.sh"), str(out)], env=peer_env,
                        capture_output=True, text=True, timeout=900)
    assert r3.returncode == 0, r3.stderr[-3000:]
    with_peer = json.loads(r3.stdout.strip().splitlines()[-1])
    peer = with_peer["peer"]
    assert peer["samples"] == 2 and peer["valid_share"] <= peer["valid_share_cleaned"] <= 1.0
    assert peer["training_steps"]["autoencoder"] >= 1 and peer["training_steps"]["transformer"] >= 1
    assert 0.0 <= peer["ae_test_triangle_accuracy"] <= 1.0 and peer["seconds"] > 0
    assert with_peer["seconds"] - summary["seconds"] < 60  # the reruns' few seconds, not the peer's
    assert with_peer["valid_share"] == summary["valid_share"]  # our rows untouched
    manifest = [json.loads(x) for x in (out / "samples_peer" / "manifest.jsonl").read_text().splitlines()]
    assert len(manifest) == 2 and all(m["decode"] == "meshgpt-pytorch" for m in manifest)
    assert "meshgpt-pytorch (lucidrains)" in (out / "table.md").read_text()
