"""The import contracts of pyproject.toml (docs/layout.md), checked by import-linter's `lint-imports`.

The checkout passes them all; a copy with one planted violation per contract fails every one, so
each contract is live (a contract that names no real module, or checks nothing, would stay kept).
"""

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CONTRACTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
#: The `lint-imports` console script, run by this interpreter (the one the tests use).
LINT = [sys.executable, "-c", "from importlinter.cli import lint_imports_command as m; m()",
        "--no-cache", "--no-logo"]


def lint_imports(root: Path) -> subprocess.CompletedProcess:
    """`lint-imports` over the packages in ``root``, with ``root``'s pyproject.toml."""
    env = dict(os.environ, PYTHONPATH=str(root))  # these packages, not an installed copy
    return subprocess.run(LINT, cwd=root, env=env, capture_output=True, text=True, timeout=120)


def test_the_checkout_keeps_every_contract():
    assert {c["type"] for c in CONTRACTS} == {"layers", "forbidden", "acyclic_siblings"}
    run = lint_imports(ROOT)
    assert run.returncode == 0, run.stdout + run.stderr
    assert f"Contracts: {len(CONTRACTS)} kept, 0 broken." in run.stdout


#: One violation per contract, appended to a module of a copy of the packages.
PLANTED = {
    # a mesh function importing the CLI (data layers) and bpy (only blender imports bpy)
    "meshgpt_data/mesh/geometry.py": "import bpy\nimport meshgpt_data.cli\n",
    # the spec importing the writer, which imports the spec (a cycle between siblings)
    "meshgpt_data/formats/spec.py": "from . import writer\n",
    # a network importing the training loop (model layers) and a stage (model reads formats)
    "meshgpt_model/nn/gpt.py": "from ..train import loop\nimport meshgpt_data.decimate.stage\n",
}


def test_a_planted_violation_breaks_each_contract(tmp_path):
    keep = shutil.ignore_patterns("__pycache__", "static", "templates")
    for package in ("meshgpt_data", "meshgpt_model"):
        shutil.copytree(ROOT / package, tmp_path / package, ignore=keep)
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    for module, lines in PLANTED.items():
        with open(tmp_path / module, "a") as f:
            f.write("\n" + lines)
    run = lint_imports(tmp_path)
    assert run.returncode == 1, run.stdout + run.stderr
    assert f"Contracts: 0 kept, {len(CONTRACTS)} broken." in run.stdout, run.stdout
    assert "meshgpt_data.mesh.geometry -> meshgpt_data.cli" in run.stdout
    assert "meshgpt_data.mesh.geometry -> bpy" in run.stdout
    assert "meshgpt_model.nn.gpt -> meshgpt_data.decimate.stage" in run.stdout
