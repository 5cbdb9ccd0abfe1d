"""pipelines/mini_meshgpt.sh end to end on a tiny budget: the plumbing, not the targets (those are
the benchmark's: bench/mini_meshgpt.py, README "Proof that it learns", docs/mini_benchmark.md)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
@pytest.mark.timeout(1800)  # a dozen CLI processes: minutes on a loaded 2-core machine
def test_mini_pipeline_runs_resumes_and_summarises(decimated, tmp_path):
    from meshgpt_data.formats.tokenized import TokenizedDataset
    from meshgpt_data.tokenize.stage import TokenizeConfig, tokenize_dataset

    out = tmp_path / "mini"
    # The first three stages are the data pipeline's own (tested elsewhere): reuse the session's
    # decimated sample tree, tokenized with a test split, and mark them done as a rerun would.
    tokenize_dataset(decimated, out / "tokenized", TokenizeConfig(test_fraction=0.4, split_seed=1))  # 4 train, 3 test
    splits = [m.split for m in TokenizedDataset(out / "tokenized")]
    assert splits.count("test") >= 2 and splits.count("train") >= 2  # the split statistics need both
    (out / ".done").mkdir(parents=True)
    for stage in ("sample", "decimate", "tokenize"):
        (out / ".done" / stage).write_text("0")
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
           "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}", "PYTHON": sys.executable,
           "AE_MINUTES": "0.05", "GPT_MINUTES": "0.05", "NUM_SAMPLES": "2", "SAMPLE_ARGS": "--beam 0 --batch-size 2 --max-faces 8", "BATCH_SIZE": "1", "GRID_ROWS": "1"}
    r = subprocess.run(["bash", str(ROOT / "pipelines" / "mini_meshgpt.sh"), str(out)], env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])  # the bench's one JSON
    assert summary == json.loads((out / "summary.json").read_text())
    assert summary["counts"]["test"] == splits.count("test")
    for stage in ("train_autoencoder", "train_gpt_codes", "train_gpt_coordinates", "sample_codes", "evaluate_coordinates"):
        assert stage in summary["stages_seconds"]
    # the time limit stopped each training run, with a checkpoint and final held-out figures
    for run in ("ae", "gpt_codes", "gpt_coordinates"):
        state = json.loads((out / run / "checkpoint" / "trainer.json").read_text())
        assert 1 <= state["step"] < 1000000
        header = (out / run / "metrics.csv").read_text().splitlines()[0]
        assert "test_" in header
    ae = summary["autoencoder"]["test"]
    assert 0.0 <= ae["triangle_accuracy"] <= 1.0 and ae["meshes"] == splits.count("test")
    for name in ("codes", "coordinates"):
        m = summary["methods"][name]
        if "error" in m:  # an untrained model may write nothing measurable: recorded, not fatal
            assert m["error"]
            continue
        generation = json.loads((out / f"generation_{name}.json").read_text())
        assert m["samples"] == 2 and 0.0 <= m["valid_share"] <= 1.0
        assert generation["generated"] + len(generation["invalid_samples"]) == 2
        assert (m["cov"] is None) == (m["valid_share"] == 0.0)  # the metrics over valid samples need one
    assert summary["split"]["test_near_train_share"] is not None and summary["split"]["train_median_nearest_chamfer"] > 0
    table = (out / "table.md").read_text()
    assert "w/o Learned Tokens" in table and "MeshGPT (learned tokens)" in table
    # a rerun skips every finished stage
    r2 = subprocess.run(["bash", str(ROOT / "pipelines" / "mini_meshgpt.sh"), str(out)], env=env,
                        capture_output=True, text=True, timeout=600)
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert r2.stderr.count("done before") == len(summary["stages_seconds"]) + 1  # + the summary itself
    assert json.loads(r2.stdout.strip().splitlines()[-1]) == summary
