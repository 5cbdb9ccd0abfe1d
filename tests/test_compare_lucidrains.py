"""bench/compare_lucidrains.py's GPT matrix runs its "ours" side end to end (tiny sizes, no
meshgpt-pytorch needed), so the comparison cannot rot between measurements."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("size", ["tiny", "tiny-hier"])
def test_gpt_matrix_ours_tiny_prints_train_and_sample_rows(size):
    r = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "compare_lucidrains.py"), "gpt-matrix", "--size", size, "--impls", "ours",
         "--repeats", "1", "--faces-scale", "1", "--only", "train:2x800,sample:1x100", "--threads", "1"],
        capture_output=True, text=True, timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    rows = [json.loads(x) for x in r.stdout.splitlines() if x.startswith("{")]
    assert [(row["mode"], row["meshes"], row["faces"]) for row in rows] == [("train", 2, 8), ("sample", 1, 1)]
    train, sample = rows
    common = {"impl", "size", "mode", "parameters", "meshes", "faces", "tokens_per_second", "peak_rss_mb",
              "peak_rss_above_imports_mb", "torch", "threads", "loadavg", "repeat"}
    assert common | {"tokens_per_step", "steps", "seconds_per_step"} <= set(train), train
    assert common | {"tokens_generated", "seconds", "seconds_per_mesh"} <= set(sample), sample
    assert train["impl"] == "ours" and train["parameters"] > 0 and train["threads"] == 1
    assert train["tokens_per_step"] == 2 * (6 * 8 + 1) and train["tokens_per_second"] > 0
    assert 1 <= sample["tokens_generated"] <= 6 + 1 and sample["seconds_per_mesh"] > 0
    assert len(train["loadavg"]) == 3
