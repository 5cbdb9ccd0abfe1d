"""bench/compare_lucidrains.py's GPT matrix runs its "ours" side end to end (tiny sizes, no
meshgpt-pytorch needed), so the comparison cannot rot between measurements."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
@pytest.mark.parametrize("size", ["tiny", "tiny-hier"])
def test_gpt_matrix_ours_tiny_prints_train_and_sample_rows(size):
    # the flat GPT samples (fp32 and bf16 weights, from a gpt-save checkpoint); the hierarchical
    # trains, plain and with activation checkpointing (the bench's training path is the same code
    # for both): four fresh processes in all
    only = ["--only", "sample:1x100"] if size == "tiny" else ["--only", "train:2x800", "--activation-checkpointing"]
    r = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "compare_lucidrains.py"), "gpt-matrix", "--size", size, "--impls", "ours",
         "--repeats", "1", "--faces-scale", "1", "--threads", "1", *only],
        capture_output=True, text=True, timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    rows = [json.loads(x) for x in r.stdout.splitlines() if x.startswith("{")]
    common = {"impl", "size", "mode", "parameters", "meshes", "faces", "tokens_per_second", "peak_rss_mb",
              "peak_rss_above_imports_mb", "torch", "threads", "loadavg", "repeat", "weights", "loaded",
              "activation_checkpointing"}
    for row in rows:
        assert common <= set(row), row
        assert row["impl"] == "ours" and row["parameters"] > 0 and row["threads"] == 1 and len(row["loadavg"]) == 3
    if size != "tiny":
        assert [row["activation_checkpointing"] for row in rows] == [False, True]
        for train in rows:
            assert (train["mode"], train["meshes"], train["faces"], train["loaded"]) == ("train", 2, 8, False)
            assert {"tokens_per_step", "steps", "seconds_per_step"} <= set(train), train
            assert train["tokens_per_step"] == 2 * (6 * 8 + 1) and train["tokens_per_second"] > 0
        assert rows[0]["parameters"] == rows[1]["parameters"]
        return
    assert [(row["mode"], row["meshes"], row["faces"], row["weights"]) for row in rows] == [
        ("sample", 1, 1, "fp32"), ("sample", 1, 1, "bf16")]
    assert rows[0]["parameters"] == rows[1]["parameters"]
    for sample in rows:
        assert {"tokens_generated", "seconds", "seconds_per_mesh"} <= set(sample), sample
        assert sample["loaded"] and 1 <= sample["tokens_generated"] <= 6 + 1 and sample["seconds_per_mesh"] > 0
