"""The decimate stage end to end: dataset contents, determinism, resume, faults, the CLI."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
from typer.testing import CliRunner

from conftest import SMALL_SWEEP, copy_without_last_shard, fingerprint
from meshgpt_data.cli import app
from meshgpt_data.decimate.config import DecimateConfig
from meshgpt_data.decimate.stage import DecimateError, decimate_tree
from meshgpt_data.formats.decimated import DecimatedDataset, read_model
from meshgpt_data.formats.spec import REJECTION_REASONS, FormatError

runner = CliRunner()


def test_dataset_contents(decimated, sample_tree):
    ds = DecimatedDataset(decimated)
    index = ds.index
    assert index["complete"] and index["discovered"] == 8
    assert index["config"]["delta"] == 0.01 and index["config"]["max_faces"] == 800
    assert index["provenance"]["worker_versions"]["blender"].startswith("4.5")
    assert index["provenance"]["blender_dissolve"]["delimit"] == []
    assert index["config"]["reorient_source"] is True
    assert index["source_root"] == str(sample_tree.resolve())
    assert [s["name"] for s in index["shards"]] == ["shard-00000", "shard-00001", "shard-00002"]
    assert index["totals"]["kept"] + index["totals"]["rejected"] == 8
    assert not (decimated / "staging").exists()
    # every model is either kept or rejected with a reason, none lost or duplicated
    rejected = {r["id"]: r for r in ds.rejections}
    assert set(ds.ids).isdisjoint(rejected)
    assert len(ds) + len(rejected) == 8
    assert all(r["reason"] in REJECTION_REASONS and r["detail"] for r in rejected.values())
    # the sample tree's curved lamps stay above 800 faces
    assert any(r["reason"] == "too_many_faces" and r["category"] == "lamp" for r in rejected.values())
    model = ds[0]
    assert model.id.count("/") == 1 and model.category in ("chair", "table", "bench", "lamp")
    assert model.selected.selected and not any(v.selected for v in model.variants[1:])
    assert model.source_faces > len(model.selected.faces)
    assert read_model(decimated, model.id).selected.faces.tolist() == model.selected.faces.tolist()
    with pytest.raises(KeyError):
        ds["no/such"]


def test_reader_checks_version(decimated, tmp_path):
    copy = tmp_path / "ds"
    shutil.copytree(decimated, copy)
    index = json.loads((copy / "index.json").read_text())
    index["version"] = 99
    (copy / "index.json").write_text(json.dumps(index))
    with pytest.raises(FormatError, match="version 99 is not supported"):
        DecimatedDataset(copy)
    with pytest.raises(FormatError, match="not a meshgpt dataset"):
        DecimatedDataset(tmp_path)


def test_one_worker_equals_two_workers(decimated, sample_tree, small_config, tmp_path):
    decimate_tree(sample_tree, tmp_path / "one", small_config, workers=1)
    assert fingerprint(tmp_path / "one") == fingerprint(decimated)


def test_rerun_of_finished_dataset_does_nothing(decimated, sample_tree, small_config, tmp_path):
    copy = tmp_path / "ds"
    shutil.copytree(decimated, copy)
    summary = decimate_tree(sample_tree, copy, small_config, workers=2)
    assert summary.processed == 0 and summary.resumed == 8
    assert fingerprint(copy) == fingerprint(decimated)


def test_resume_refuses_other_config(decimated, sample_tree, small_config, tmp_path):
    copy = tmp_path / "ds"
    shutil.copytree(decimated, copy)
    other = DecimateConfig(**{**small_config.__dict__, "delta": 0.02})
    with pytest.raises(DecimateError, match="delta differ"):
        decimate_tree(sample_tree, copy, other, workers=1)


def test_refuses_foreign_output_directory(sample_tree, small_config, tmp_path):
    (tmp_path / "precious.txt").write_text("keep me")
    with pytest.raises(DecimateError, match="not a meshgpt dataset"):
        decimate_tree(sample_tree, tmp_path, small_config, workers=1)
    assert (tmp_path / "precious.txt").read_text() == "keep me"


def cli_command(src, out, config) -> list[str]:
    """The decimate CLI as a separate process, with the run's config, two workers."""
    return [
        sys.executable, "-m", "meshgpt_data.cli", "decimate", str(src), "--out", str(out),
        "--shard-size", str(config.shard_size), "--timeout", str(int(config.timeout)),
        "--angles", ",".join(f"{a:g}" for a in config.angles), "--workers", "2", "--no-progress",
    ]


def shards_listed(out) -> int:
    try:
        return len(json.loads((out / "index.json").read_text())["shards"])
    except (OSError, ValueError, KeyError):
        return 0  # not written yet (it is replaced atomically, so never half-written)


@pytest.mark.slow
def test_kill_9_then_rerun_equals_uninterrupted(decimated, sample_tree, small_config, tmp_path):
    out = tmp_path / "killed"
    cmd = cli_command(sample_tree, out, small_config)
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    # wait until the run is part-way: the index lists its first shard, not everything
    deadline = time.time() + 120
    while time.time() < deadline and not shards_listed(out):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the parent and its workers, as on a lost machine
    proc.wait()
    index = json.loads((out / "index.json").read_text())
    assert not index["complete"] and 1 <= len(index["shards"]) < 3
    summary = decimate_tree(sample_tree, out, small_config, workers=2)
    assert summary.resumed >= 3 and summary.processed <= 5
    assert fingerprint(out) == fingerprint(decimated)


@pytest.mark.slow
def test_ctrl_c_then_rerun_equals_uninterrupted(decimated, sample_tree, small_config, tmp_path):
    out = tmp_path / "interrupted"
    cmd = cli_command(sample_tree, out, small_config)
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not list((out / "staging").glob("*.npz")):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal sends to the whole process group
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "rerun the same command to resume" in stderr
    summary = decimate_tree(sample_tree, out, small_config, workers=2)
    assert summary.resumed >= 1
    assert fingerprint(out) == fingerprint(decimated)


def test_overwrite_starts_again(decimated, sample_tree, small_config, tmp_path):
    copy = tmp_path / "ds"
    shutil.copytree(decimated, copy)
    other = DecimateConfig(**{**small_config.__dict__, "delta": 0.02, "limit": 1})
    summary = decimate_tree(sample_tree, copy, other, workers=1, overwrite=True)
    assert summary.discovered == 1 and summary.processed == 1
    assert DecimatedDataset(copy).index["config"]["delta"] == 0.02


def test_second_writer_is_refused(sample_tree, small_config, tmp_path):
    import fcntl

    out = tmp_path / "ds"
    out.mkdir()
    with open(out / ".lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(DecimateError, match="another run is writing"):
            decimate_tree(sample_tree, out, small_config, workers=1)


def test_damaged_staged_file_is_redone(decimated, sample_tree, small_config, tmp_path):
    """A staged result torn by a crash (not possible with rename, but disks lie) is redone."""
    from meshgpt_data.formats.decimated import Shard
    from meshgpt_data.formats.spec import staged_name

    out = tmp_path / "ds"
    last = copy_without_last_shard(decimated, out)
    first_id = Shard(decimated / last["path"]).attrs["sources"][0]["id"]
    (out / "staging").mkdir(exist_ok=True)
    (out / "staging" / staged_name(first_id)).write_bytes(b"torn")
    summary = decimate_tree(sample_tree, out, small_config, workers=1)
    assert summary.processed == last["models"]
    assert fingerprint(out) == fingerprint(decimated)


@pytest.mark.slow
def test_segfault_and_hang_cost_only_their_model(sample_tree, tmp_path):
    import faults

    src = faults.faulty_tree(sample_tree, tmp_path)
    shutil.copytree(sample_tree / "04379243", src / "04379243")
    config = DecimateConfig(timeout=8, shard_size=2, angles=SMALL_SWEEP)
    summary = decimate_tree(src, tmp_path / "out", config, workers=2, worker_fn=faults.faulty)
    reasons = {r["id"]: r["reason"] for r in summary.rejections}
    assert reasons["03001627/crash0000"] == "crashed"
    assert reasons["03001627/hang00000"] == "timeout"
    assert summary.kept >= 2  # the tables around them were processed normally
    crash = next(r for r in summary.rejections if r["reason"] == "crashed")
    assert "SIGSEGV" in crash["detail"]


# -- CLI -----------------------------------------------------------------------------------------


def test_cli_sample_decimate_export(tmp_path):
    src, out, exp = tmp_path / "src", tmp_path / "ds", tmp_path / "obj"
    r = runner.invoke(app, ["sample", str(src), "--count", "1", "--seed", "3"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(
        app, ["decimate", str(src), "--out", str(out), "--json", "--workers", "2", "--category", "chair", "--category", "04379243"]
    )
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)  # stdout holds exactly one JSON object: bpy's prints go elsewhere
    assert report["discovered"] == 2 and report["kept"] + report["rejected"] == 2
    assert {"discovered", "kept", "rejected", "rejections"} <= set(report)
    r = runner.invoke(app, ["export", str(out), "--out", str(exp), "--variants", "all"])
    assert r.exit_code == 0, r.output
    records = [json.loads(line) for line in (exp / "manifest.jsonl").read_text().splitlines()]
    selected = [x for x in records if x["variant"] == "selected"]
    assert len(selected) == report["kept"]
    for x in records:
        assert {"id", "synset", "model_id", "angle", "hausdorff", "faces", "vertices"} <= set(x)
        text = (exp / x["path"]).read_text()
        assert text.count("\nf ") == x["faces"] and text.count("\nv ") == x["vertices"]
    for x in selected:
        assert (exp / x["synset"] / f"{x['model_id']}.obj").is_file()


def flat(output: str) -> str:
    """CLI output with rich's box drawing and line wrapping undone."""
    return " ".join(output.replace("│", " ").split())


def test_cli_errors_are_clear(tmp_path):
    r = runner.invoke(app, ["decimate", str(tmp_path / "nope")])
    assert r.exit_code == 2 and "does not exist" in flat(r.output)
    (tmp_path / "src" / "03001627").mkdir(parents=True)
    r = runner.invoke(app, ["decimate", str(tmp_path / "src"), "--out", str(tmp_path / "o"), "--category", "sofa"])
    assert r.exit_code == 2 and "unknown category 'sofa'" in flat(r.output)
    r = runner.invoke(app, ["decimate", str(tmp_path / "src"), "--up-axis", "w"])
    assert r.exit_code == 2 and "'--up-axis'" in flat(r.output) and "'w' is not one of 'x', 'y', 'z'" in flat(r.output)


def test_cli_export_of_a_non_dataset(tmp_path):
    r = runner.invoke(app, ["export", str(tmp_path), "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "not a meshgpt dataset" in flat(r.output)


def test_cli_limit_and_plain_folder(real_tree, tmp_path):
    r = runner.invoke(app, ["decimate", str(real_tree), "--out", str(tmp_path / "o"), "--json", "--limit", "2", "--workers", "1", "--no-progress"])
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)
    assert report["discovered"] == 2  # bone, cow (sorted), cube left out
    ids = set(DecimatedDataset(tmp_path / "o").ids) | {x["id"] for x in report["rejections"]}
    assert ids == {"bone", "cow"}
