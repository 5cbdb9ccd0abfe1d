"""evaluate generation / novelty warn when the sets are too small for their figures to mean much."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import trimesh

from meshgpt_model.evaluate.sample_size import MIN_SHAPES, novelty_warnings, set_size_warnings

BIN = Path(sys.executable).parent


def test_the_rules():
    assert set_size_warnings(MIN_SHAPES, MIN_SHAPES) == []
    assert set_size_warnings(2 * MIN_SHAPES, MIN_SHAPES) == []
    few = set_size_warnings(3, 1)
    assert len(few) == 3
    assert few[0].startswith("only 1 reference shape: COV moves in steps of 100 points")
    assert few[1].startswith("only 3 generated meshes: 1-NNA moves in steps of 25 points")
    assert "1-NNA's ideal of 50 % holds for sets of equal size only" in few[2]
    assert novelty_warnings(MIN_SHAPES, MIN_SHAPES) == []
    assert len(novelty_warnings(3, 2, k=3)) == 2 and "fewer than k = 3" in novelty_warnings(3, 2, k=3)[1]


@pytest.mark.slow
def test_evaluate_generation_warns_on_three_samples_against_the_test_split(tokenized, tmp_path):
    pytest.importorskip("torch")
    samples = tmp_path / "samples"
    samples.mkdir()
    for i in range(3):
        trimesh.creation.box((1.0, 0.5 + 0.1 * i, 0.3)).export(samples / f"s{i}.obj")
    r = subprocess.run([str(BIN / "meshgpt-model"), "evaluate", "generation", "--samples", str(samples),
                        "--reference", str(tokenized), "--split", "test", "--points", "256", "--device", "cpu", "--json"],
                       capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    n_ref = report["reference"]
    assert n_ref < MIN_SHAPES and report["generated"] == 3
    warnings = [x.removeprefix("warning: ") for x in r.stderr.splitlines() if x.startswith("warning: ")]
    assert warnings == report["warnings"] and len(warnings) >= 2
    assert warnings[0].startswith(f"only {n_ref} reference shape")
    assert any(w.startswith("only 3 generated meshes") for w in warnings)
    # progress in a log: plain lines, not a bar drawn at the end
    assert "━" not in r.stderr and "chamfer gen x ref: 3/" in r.stderr and "(100.0%)" in r.stderr
    r = subprocess.run([str(BIN / "meshgpt-model"), "evaluate", "novelty", "--samples", str(samples), "--train", str(tokenized),
                        "--out", str(tmp_path / "nov"), "--points", "256", "--device", "cpu", "--no-strips", "--json"],
                       capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["warnings"] and summary["warnings"][0].startswith("only 3 samples: the 5th and 95th percentiles")
    assert f"warning: {summary['warnings'][0]}" in r.stderr
