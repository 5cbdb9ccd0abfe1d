"""A chunk file of a dataset deleted, cut short or zeroed in place: every read path refuses the
shard, naming it, the array and what to do, and verify says what is wrong in one line a fault.
(zarr itself reads a missing chunk as the fill value: all-zero faces, without a word.)"""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from meshgpt_data.cli import app as data_app
from meshgpt_data.formats.spec import FormatError
from meshgpt_data.formats.tokenized import TokenizedDataset

runner = CliRunner()


def chunk_file(dataset: Path, array: str = "faces") -> Path:
    files = [f for f in (dataset / "shards" / "shard-00000.zarr" / array).rglob("*") if f.is_file() and f.name != "zarr.json"]
    assert len(files) == 1, files
    return files[0]


def damage(dataset: Path, how: str, array: str = "faces") -> Path:
    f = chunk_file(dataset, array)
    if how == "deleted":
        f.unlink()
    elif how == "truncated":
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    else:  # zeroed in place: same size, other bytes
        f.write_bytes(bytes(f.stat().st_size))
    return f


@pytest.fixture
def copy(tokenized, tmp_path) -> Path:
    out = tmp_path / "tokenized"
    shutil.copytree(tokenized, out)
    return out


@pytest.mark.parametrize("how", ["deleted", "truncated", "zeroed"])
def test_every_read_path_refuses_a_damaged_chunk(copy, how, tmp_path):
    damage(copy, how)
    with pytest.raises(FormatError, match=r"shard-00000\.zarr.*faces.*verify"):
        list(TokenizedDataset(copy))  # the reader
    with pytest.raises(FormatError, match="faces"):
        TokenizedDataset(copy, split="train")[0]
    r = runner.invoke(data_app, ["info", str(copy)])
    assert r.exit_code != 0 and "faces" in r.output and "shard-00000" in r.output, r.output
    r = runner.invoke(data_app, ["export", str(copy), "--out", str(tmp_path / "export")])
    assert r.exit_code != 0 and "faces" in r.output, r.output
    r = runner.invoke(data_app, ["verify", str(copy), "--json"])
    report = json.loads(r.stdout.strip().splitlines()[-1])
    assert r.exit_code != 0 and not report["ok"]
    faces = [p for p in report["problems"] if "faces" in p]
    assert len(faces) == 1, report["problems"]  # one line for the fault
    if how == "deleted":
        assert "missing chunk" in faces[0]


@pytest.mark.parametrize("how", ["deleted", "zeroed"])
def test_training_refuses_a_damaged_chunk(copy, how, tmp_path):
    pytest.importorskip("torch")
    from meshgpt_model.cli import app as model_app

    damage(copy, how)
    r = runner.invoke(model_app, ["train", "autoencoder", "--data", str(copy), "--out", str(tmp_path / "ae"),
                                  "--preset", "tiny", "--max-steps", "1", "--device", "cpu", "--batch-size", "2"])
    assert r.exit_code != 0 and "faces" in r.output and "verify" in r.output, r.output


def test_a_chunk_zarr_left_out_because_it_equals_the_fill_value_is_not_a_fault(copy):
    """zarr writes no chunk for an array that is all fill value (every model in one split, say):
    that array is whole, and the stored checksum says so."""
    from meshgpt_data.formats.chunks import chunk_problems
    from meshgpt_data.formats.spec import array_checksum

    shard = copy / "shards" / "shard-00000.zarr"
    meta = json.loads((shard / "zarr.json").read_text())
    ds = TokenizedDataset(copy)
    zeros = np.zeros(len(ds._shards[0].read("mesh_variant")), np.uint8)
    checksums = {"mesh_variant": array_checksum(zeros)}
    (f := chunk_file(copy, "mesh_variant")).unlink()
    assert chunk_problems(shard, ["mesh_variant"], checksums) == []  # all fill: nothing lost
    real = meta["attributes"]["checksums"]["mesh_variant"]
    assert real != checksums["mesh_variant"]  # the real array is not all zeros (it has augmentation meshes)
    assert "missing chunk" in chunk_problems(shard, ["mesh_variant"], {"mesh_variant": real})[0]
    assert not f.exists()


def test_an_intact_dataset_reads_as_before(copy):
    ds = TokenizedDataset(copy)
    assert len(ds) > 0 and all(len(m.faces) for m in ds)
    r = runner.invoke(data_app, ["verify", str(copy), "--json"])
    assert r.exit_code == 0, r.output
