"""The datasets as a library and the CLIs' contract with a user: split views that stay closed,
no silent empty or merged outputs, the public names, the version and shell completion."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from meshgpt_data.cli import app as data_app
from meshgpt_data.formats.tokenized import TokenizedDataset

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[2]


def test_a_split_view_does_not_hand_out_models_of_another_split(tokenized):
    ds = TokenizedDataset(tokenized)
    train, test = ds.filter(split="train"), TokenizedDataset(tokenized, split="test")
    test_id = next(m.id for m in ds if m.split == "test")
    train_id = next(m.id for m in ds if m.split == "train")
    assert test_id in ds and test_id in test and test_id not in train and train_id in train
    assert test[test_id].id == test_id and train[train_id].split == "train"
    with pytest.raises(KeyError, match=r"not in this view \(split=train\).*test split"):
        train[test_id]
    with pytest.raises(KeyError, match="not in this view"):
        train.variants(test_id)
    with pytest.raises(KeyError, match="no model"):
        train["nosuch/model"]
    assert "nosuch/model" not in ds


def test_tokenize_that_keeps_no_model_fails_with_the_rejection_counts(decimated, tmp_path):
    r = runner.invoke(data_app, ["tokenize", str(decimated), "--out", str(tmp_path / "t"), "--max-faces", "1",
                                 "--no-progress"])
    assert r.exit_code == 1, r.output
    assert "no model kept" in r.output and "rejected" in r.output, r.output


def test_export_refuses_a_folder_that_holds_files_unless_told(tokenized, tmp_path):
    out = tmp_path / "export"
    assert runner.invoke(data_app, ["export", str(tokenized), "--out", str(out)]).exit_code == 0
    first = sorted(p.name for p in out.rglob("*"))
    r = runner.invoke(data_app, ["export", str(tokenized), "--out", str(out)])
    assert r.exit_code == 2 and "not empty" in r.output and "--overwrite" in r.output
    (out / "stray.obj").write_text("v 0 0 0\n")
    r = runner.invoke(data_app, ["export", str(tokenized), "--out", str(out), "--overwrite"])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in out.rglob("*")) == first  # replaced, not merged
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    r = runner.invoke(data_app, ["export", str(tokenized), "--out", str(other), "--overwrite"])
    assert r.exit_code == 2 and "not exported meshes" in r.output and (other / "notes.txt").read_text() == "keep me"


@pytest.mark.slow
def test_the_packages_export_their_public_names_lazily_and_know_their_version():
    code = ("import sys, meshgpt_data, meshgpt_model; light = 'torch' not in sys.modules and 'zarr' not in sys.modules; "
            "from meshgpt_data import TokenizedDataset, DecimatedDataset, FormatError, verify; "
            "from meshgpt_model import MeshTokenDataset, PeerDataset, MeshAutoencoder, GPT; "
            "import json; print(json.dumps([light, meshgpt_data.__version__, meshgpt_model.__version__, "
            "sorted(meshgpt_data.__all__), TokenizedDataset.__module__]))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr
    light, v1, v2, names, module = json.loads(r.stdout)
    assert light and v1 == v2 != "unknown" and "TokenizedDataset" in names
    assert module == "meshgpt_data.formats.tokenized"
    for package in ("meshgpt_data", "meshgpt_model"):
        assert (ROOT / package / "py.typed").is_file()
    import meshgpt_data

    with pytest.raises(AttributeError, match="no attribute"):
        meshgpt_data.NoSuchName  # noqa: B018


@pytest.mark.parametrize("cli", ["meshgpt-data", "meshgpt-model"])
def test_both_clis_print_their_version_and_offer_shell_completion(cli):
    exe = Path(sys.executable).parent / cli
    r = subprocess.run([str(exe), "--version"], capture_output=True, text=True, timeout=60)
    import meshgpt_data

    assert r.returncode == 0 and r.stdout.strip() == f"{cli} {meshgpt_data.__version__}"
    r = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=60)
    assert "--install-completion" in r.stdout and "--version" in r.stdout


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_core_install_without_blender_or_torch_reads_verifies_and_exports(tokenized, tmp_path):
    """`pip install meshgpt` (no extras): numpy, zarr, typer, rich. The dataset tools work; a
    command that needs an extra says which."""
    venv = tmp_path / "core"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    r = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "-e", str(ROOT), "-c",
                        str(ROOT / "constraints" / "lock.txt")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    listed = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "list", "--format", "json"], capture_output=True,
                            text=True, check=True).stdout
    names = {p["name"].lower() for p in json.loads(listed)}
    assert {"numpy", "zarr", "typer"} <= names and not names & {"bpy", "torch", "pymeshlab", "trimesh"}
    exe = venv / "bin" / "meshgpt-data"
    verified = subprocess.run([str(exe), "verify", str(tokenized)], capture_output=True, text=True, check=True)
    assert "PASS" in verified.stdout + verified.stderr
    info = json.loads(subprocess.run([str(exe), "info", str(tokenized), "--json"], capture_output=True, text=True,
                                     check=True).stdout)
    subprocess.run([str(exe), "export", str(tokenized), "--out", str(tmp_path / "obj")], capture_output=True, check=True)
    assert len(list((tmp_path / "obj").rglob("*.obj"))) == info["models"]
    code = ("from meshgpt_data import TokenizedDataset; import sys; ds = TokenizedDataset(sys.argv[1]); "
            "print(len(ds), sum(len(m.faces) for m in ds))")
    out = subprocess.run([str(venv / "bin" / "python"), "-c", code, str(tokenized)], capture_output=True, text=True,
                         check=True).stdout.split()
    ds = TokenizedDataset(tokenized)
    assert [int(x) for x in out] == [len(ds), sum(len(m.faces) for m in ds)]
    r = subprocess.run([str(exe), "sample", str(tmp_path / "tree"), "--count", "1"], capture_output=True, text=True)
    assert r.returncode == 1 and "meshgpt[decimate]" in r.stderr and "Traceback" not in r.stderr
    # datasets.md's Hugging Face recipe, in the same environment with `pip install datasets` (which
    # takes numpy 2: the reader runs on it too), checked against the reader row by row
    r = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "datasets"], capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    doc = (ROOT / "datasets.md").read_text()
    snippet = re.search(r"### Into Hugging Face.*?```python\n(.*?)```", doc, re.S).group(1)
    check = (snippet + "\nimport json, numpy, pyarrow.parquet as pq\n"
             "table = pq.read_table(PARQUET).to_pylist()\n"
             "train = list(TokenizedDataset(TOKENIZED, split='train'))\n"
             "same = [r['id'] == m.id and numpy.array_equal(numpy.array(r['faces']), m.faces) and "
             "numpy.array_equal(numpy.array(r['vertices']), m.vertices) for r, m in zip(table, train)]\n"
             "print(json.dumps([len(table), len(train), all(same), numpy.__version__]))\n")
    script = tmp_path / "recipe.py"
    script.write_text(f"TOKENIZED = {str(tokenized)!r}\nCACHE = {str(tmp_path / 'hf')!r}\n"
                      f"PARQUET = {str(tmp_path / 'train.parquet')!r}\n" + check)
    r = subprocess.run([str(venv / "bin" / "python"), str(script)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    rows, models, same, numpy_version = json.loads(r.stdout.strip().splitlines()[-1])
    assert rows == models == len(TokenizedDataset(tokenized, split="train")) > 0 and same, (rows, models, numpy_version)


def test_the_shuffling_sampler_is_seeded_per_epoch_and_the_same_for_any_worker_count(tokenized):
    pytest.importorskip("torch")
    from meshgpt_model import BlockShuffleSampler, MeshTokenDataset

    data = MeshTokenDataset(tokenized, split="train")
    sampler = BlockShuffleSampler(data, seed=3)
    first = list(sampler)
    assert sorted(first) == list(range(len(data))) and first == list(BlockShuffleSampler(data, seed=3))
    sampler.set_epoch(1)
    assert sorted(sampler) == list(range(len(data))) and list(sampler) != first
    orders = []
    for workers in (0, 2):
        loader = data.loader(batch_size=2, shuffle=True, num_workers=workers, seed=3)
        orders.append([int(i) for batch in loader for i in batch["index"]])
    assert orders[0] == orders[1] == first  # the order is the sampler's, whatever the workers
    plain = data.loader(batch_size=4, shuffle=False)
    assert [int(i) for batch in plain for i in batch["index"]] == list(range(len(data)))
