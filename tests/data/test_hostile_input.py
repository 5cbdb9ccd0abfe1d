"""Nothing a source tree or a user's environment does stops a run, crashes
the CLI with a traceback, or writes data others cannot read or outside ``--out``."""

import errno
import json
import os
import shutil
import socket
import stat
import warnings
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest
import trimesh
import zarr
from typer.testing import CliRunner

from meshgpt_data.cli import app
from meshgpt_data.decimate.config import DecimateConfig
from meshgpt_data.decimate.discovery import SourceWarning, discover
from meshgpt_data.decimate.stage import DecimateError, decimate_tree
from meshgpt_data.formats import spec as fmt
from meshgpt_data.formats.decimated import DecimatedDataset
from meshgpt_data.formats.spec import FormatError, category_problem, id_problem
from meshgpt_data.mesh.geometry import GeometryError
from meshgpt_data.mesh.reading import count_faces, read_mesh
from meshgpt_data.tokenize.stage import TokenizeError, tokenize_dataset

from conftest import PYMESHLAB_MESHES, REAL_MESHES
from test_bad_input import CUBE_QUADS

runner = CliRunner()


def one_line_error(r) -> str:
    """The CLI's error output, asserting it is one line and no traceback."""
    text = r.output.strip()
    assert "Traceback" not in text, text
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert len(text.splitlines()) == 1, text
    return text


def grid_obj(n: int) -> str:
    """An OBJ strip of ``n`` triangles (n + 2 vertices)."""
    v = [f"v {i // 2} {i % 2} 0" for i in range(n + 2)]
    f = [f"f {i + 1} {i + 2} {i + 3}" if i % 2 == 0 else f"f {i + 2} {i + 1} {i + 3}" for i in range(n)]
    return "\n".join(v + f) + "\n"


def hostile_tree(root: Path) -> Path:
    """A plain folder with one of everything a real tree can hold."""
    (root / "good").mkdir(parents=True)
    (root / "good" / "cube.obj").write_text(CUBE_QUADS)
    (root / "good" / "hog.obj").write_text(CUBE_QUADS)  # faults.faulty allocates without end
    (root / "big.obj").write_text(grid_obj(20))
    os.mkfifo(root / "fifo.obj")
    os.symlink("/dev/zero", root / "zero.obj")
    os.symlink(root / "gone.obj", root / "broken.obj")
    sock = socket.socket(socket.AF_UNIX)
    sock.bind(str(root / "sock.obj"))
    sock.close()
    with open(os.path.join(os.fsencode(root), b"caf\xe9.obj"), "w") as f:  # not UTF-8
        f.write(CUBE_QUADS)
    (root / "line\nbreak.obj").write_text(CUBE_QUADS)
    (root / "x.obj").write_text(CUBE_QUADS)
    (root / "x.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    return root


EXPECTED = {
    "fifo": "not_regular",
    "zero": "not_regular",
    "sock": "not_regular",
    "broken": "missing",
    "caf\\xe9": "bad_name",
    "line\nbreak": "bad_name",
    "x": "ambiguous",
}


def test_discovery_records_what_it_must_not_open(tmp_path):
    root = hostile_tree(tmp_path / "src")
    entries = {e.id: e for e in discover(root)}  # would block forever if it opened the FIFO
    assert {k: entries[k].reason for k in EXPECTED} == EXPECTED
    assert all(entries[k].problem for k in EXPECTED)
    assert "/dev/zero" in entries["zero"].problem and "FIFO" in entries["fifo"].problem
    assert "x.obj" in entries["x"].problem and "x.off" in entries["x"].problem
    for k in ("good/cube", "good/hog", "big"):
        assert not entries[k].problem
    for e in entries.values():
        e.id.encode("utf-8")  # every id is a plain string: the plan digest and JSON can hold it


def test_read_mesh_never_reads_a_fifo_or_a_device(tmp_path):
    os.mkfifo(tmp_path / "f.obj")
    os.symlink("/dev/zero", tmp_path / "z.obj")
    for name in ("f.obj", "z.obj"):
        with pytest.raises(GeometryError) as e:
            read_mesh(tmp_path / name)
        assert e.value.reason == "not_regular"


def test_too_large_is_rejected_before_parsing(tmp_path):
    path = tmp_path / "big.obj"
    path.write_text(grid_obj(20))
    with pytest.raises(GeometryError) as e:
        read_mesh(path, max_faces=19)
    assert e.value.reason == "too_large" and "before loading" in e.value.detail
    assert len(read_mesh(path, max_faces=20)[1]) == 20
    quads = tmp_path / "quads.obj"  # 6 polygons counted, 12 triangles loaded
    quads.write_text(CUBE_QUADS)
    with pytest.raises(GeometryError) as e:
        read_mesh(quads, max_faces=11)
    assert e.value.reason == "too_large" and "12 triangles" in e.value.detail


@pytest.mark.parametrize("name", REAL_MESHES + ["bunny10k_textured.obj", "airplane.obj", "colored_airplane.ply"])
def test_face_count_is_a_lower_bound_of_what_trimesh_loads(name, tmp_path):
    path = PYMESHLAB_MESHES / name
    data = path.read_bytes()
    counted = count_faces(data, path.suffix)
    loaded = len(trimesh.load(path, force="mesh", process=False).faces)
    assert counted is not None and 0 < counted <= loaded
    # the same mesh as binary STL, ASCII STL, PLY and OFF: the header count is exact
    mesh = trimesh.Trimesh(*read_mesh(path), process=False)
    for suffix in (".stl", ".ply", ".off"):
        out = tmp_path / f"m{suffix}"
        mesh.export(out)
        assert count_faces(out.read_bytes(), suffix) == len(mesh.faces), suffix
    out = tmp_path / "ascii.stl"
    out.write_bytes(trimesh.exchange.stl.export_stl_ascii(mesh).encode())
    assert count_faces(out.read_bytes(), ".stl") == len(mesh.faces)


def test_hostile_tree_run_finishes_and_records_every_reason(tmp_path):
    import faults

    root = hostile_tree(tmp_path / "src")
    assert np.empty(faults.HOG_BYTES, np.uint8).nbytes  # uncapped, the hog's allocation succeeds
    config = DecimateConfig(
        angles=(1.0, 10.0), max_source_faces=12, worker_memory=3 << 30, shard_size=4, timeout=60
    )
    summary = decimate_tree(root, tmp_path / "out", config, workers=1, worker_fn=faults.faulty)
    reasons = {r["id"]: r["reason"] for r in summary.rejections}
    assert {k: reasons[k] for k in EXPECTED} == EXPECTED
    assert reasons["big"] == "too_large"
    assert reasons["good/hog"] == "worker_memory"
    hog = next(r for r in summary.rejections if r["id"] == "good/hog")
    assert "out of memory" in hog["detail"] and "3 GiB" in hog["detail"], hog
    assert summary.kept == 1 and DecimatedDataset(tmp_path / "out").ids == ["good/cube"]
    index = json.loads((tmp_path / "out" / "index.json").read_text())
    assert index["complete"] and index["runs"][-1]["worker_memory"] == 3 << 30
    assert "worker_memory" not in index["config"]  # a run's limit, not the dataset's identity
    # the workers' real pymeshlab version, not "unknown"
    assert index["provenance"]["worker_versions"]["pymeshlab"] == metadata.version("pymeshlab")
    # every rejection reason is one the format documents
    assert set(reasons.values()) <= set(fmt.REJECTION_REASONS)


def test_parent_of_a_shapenet_root_warns_and_an_empty_source_fails(tmp_path):
    (tmp_path / "parent" / "ShapeNetCore.v2" / "03001627").mkdir(parents=True)
    with pytest.warns(SourceWarning, match="parent of a ShapeNet root"):
        assert discover(tmp_path / "parent") == []
    r = runner.invoke(app, ["decimate", str(tmp_path / "parent"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2
    lines = [" ".join(line.split()) for line in r.output.strip().splitlines()]
    assert "Traceback" not in r.output
    assert any(line.startswith("warning:") and "ShapeNetCore.v2" in line for line in lines), lines
    assert lines[-1].startswith("error: no models found under"), lines
    (tmp_path / "empty").mkdir()
    with pytest.raises(DecimateError, match="no models found"):
        decimate_tree(tmp_path / "empty", tmp_path / "o2", DecimateConfig())
    assert not (tmp_path / "o2").exists()  # nothing created for a run that cannot start


def test_model_ids_and_categories_rules():
    for good in ("03001627/1a2b", "chairs/sub/x", "x", "caf\u00e9"):
        assert id_problem(good) == "", good
    for bad in ("../escape/pwned", "/abs", "a//b", "a/", "a/./b", "a\\b", "a\x00b", "a\nb", "", 3):
        assert id_problem(bad), bad
    assert category_problem("") == "" and category_problem("chair") == ""
    for bad in ("a/b", "..", "a\x00", None):
        assert category_problem(bad), bad


def edit_attrs(shard: Path, **changes) -> None:
    group = zarr.open_group(str(shard), mode="r+")
    group.attrs.update(changes)


def test_an_edited_id_cannot_make_export_write_outside_out(decimated, tmp_path):
    copy = tmp_path / "ds"
    shutil.copytree(decimated, copy)
    shard = copy / "shards" / "shard-00000.zarr"
    ids = list(zarr.open_group(str(shard), mode="r").attrs["model_ids"])
    edit_attrs(shard, model_ids=["../escape/pwned", *ids[1:]])
    with pytest.raises(FormatError, match="shard-00000.*'../escape/pwned'"):
        DecimatedDataset(copy)
    out = tmp_path / "export" / "out"
    r = runner.invoke(app, ["export", str(copy), "--out", str(out)])
    assert r.exit_code == 2 and "../escape/pwned" in one_line_error(r)
    assert not (tmp_path / "export" / "escape").exists()
    assert not list(tmp_path.rglob("pwned*"))
    from meshgpt_data.toolkit.verify import verify

    assert any("'../escape/pwned' is invalid" in p for p in verify(copy).problems)
    r = runner.invoke(app, ["info", str(copy)])
    assert r.exit_code == 2 and "../escape/pwned" in one_line_error(r)
    edit_attrs(shard, model_ids=ids, model_categories=["../x"] * len(ids))
    with pytest.raises(FormatError, match="category"):
        DecimatedDataset(copy)


def test_writer_refuses_an_invalid_id(tmp_path):
    arrays = {"a": np.zeros(3, np.int32)}
    with pytest.raises(FormatError, match="invalid"):
        fmt_dir = tmp_path / "s.zarr"
        from meshgpt_data.formats.writer import write_group

        write_group(fmt_dir, arrays, {"model_ids": ["a/../b"], "model_categories": ["a"]})
    assert not (tmp_path / "s.zarr").exists()


def test_tokenize_stops_at_a_damaged_source_shard(decimated, tmp_path):
    copy = tmp_path / "ds"
    shutil.copytree(decimated, copy)
    group = zarr.open_group(str(copy / "shards" / "shard-00001.zarr"), mode="r+")
    v = group["vertices"][...]
    v[0] += 0.25  # still a valid zarr array: only the checksum can tell
    group["vertices"][...] = v
    with pytest.raises(TokenizeError, match="shard-00001.*damaged.*vertices"):
        tokenize_dataset(copy, tmp_path / "tok")
    index = json.loads((tmp_path / "tok" / "index.json").read_text())
    assert [s["name"] for s in index["shards"]] == ["shard-00000"] and not index["complete"]
    r = runner.invoke(app, ["tokenize", str(copy), "--out", str(tmp_path / "tok"), "--no-progress"])
    assert r.exit_code == 2 and "shard-00001" in one_line_error(r)


def test_files_get_the_users_umask(tmp_path):
    from meshgpt_data.formats.writer import write_group

    old = os.umask(0o027)
    try:
        fmt.atomic_write_text(tmp_path / "index.json", "{}")
        write_group(tmp_path / "g.zarr", {"a": np.zeros(3)}, {})
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "index.json").stat().st_mode) == 0o640
    assert stat.S_IMODE((tmp_path / "g.zarr").stat().st_mode) == 0o750


def test_a_dataset_is_readable_by_others(decimated, tokenized):
    for dataset in (decimated, tokenized):
        for path in [dataset, *dataset.rglob("*")]:
            if path.name == ".lock":
                continue
            assert path.stat().st_mode & 0o004, path  # world-readable under umask 022
            if path.is_dir():
                assert path.stat().st_mode & 0o001, path


# -- errors a user causes: one line and an exit code ----------------------------------------------


def test_out_naming_a_tokenized_dataset_or_a_damaged_index(tokenized, decimated, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "m.obj").write_text(CUBE_QUADS)
    r = runner.invoke(app, ["decimate", str(src), "--out", str(tokenized)])
    assert r.exit_code == 2 and "holds a meshgpt-tokenized dataset" in one_line_error(r)
    r = runner.invoke(app, ["tokenize", str(decimated), "--out", str(decimated)])
    assert r.exit_code == 2 and "holds a meshgpt-decimated dataset" in one_line_error(r)
    damaged = tmp_path / "damaged"
    shutil.copytree(decimated, damaged)
    (damaged / "index.json").write_text('{"format": "meshgpt-decimated", "vers')
    r = runner.invoke(app, ["decimate", str(src), "--out", str(damaged)])
    assert r.exit_code == 2 and "index.json is unreadable" in one_line_error(r)
    for command in (["tokenize", str(damaged), "--out", str(tmp_path / "t")], ["info", str(damaged)],
                    ["export", str(damaged), "--out", str(tmp_path / "e")]):
        r = runner.invoke(app, command)
        assert r.exit_code == 2 and "index.json is unreadable" in one_line_error(r), command


def test_disk_full_during_tokenize_keeps_finished_shards(decimated, tmp_path, monkeypatch):
    import meshgpt_data.tokenize.stage as tok

    real, calls = tok.write_group, []

    def full_disk(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(args[0]))
        return real(*args, **kwargs)

    monkeypatch.setattr(tok, "write_group", full_disk)
    r = runner.invoke(app, ["tokenize", str(decimated), "--out", str(tmp_path / "tok"), "--no-progress"])
    assert r.exit_code == 1 and "No space left on device" in one_line_error(r)
    monkeypatch.setattr(tok, "write_group", real)
    r = runner.invoke(app, ["tokenize", str(decimated), "--out", str(tmp_path / "tok"), "--json"])
    assert r.exit_code == 0 and json.loads(r.stdout)["resumed_shards"] == 1


def test_disk_full_during_decimate_then_resume(sample_tree, tmp_path, monkeypatch):
    import meshgpt_data.decimate.stage as dec

    real, calls = dec.stage_result, []

    def full_disk(path, result):
        calls.append(1)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return real(path, result)

    src = tmp_path / "src"
    shutil.copytree(sample_tree / "04379243", src / "tables")
    command = ["decimate", str(src), "--out", str(tmp_path / "o"), "--angles", "1,10",
               "--hausdorff-samples", "200", "--workers", "1", "--no-progress", "--json"]
    monkeypatch.setattr(dec, "stage_result", full_disk)
    r = runner.invoke(app, command)
    assert r.exit_code == 1 and "No space left on device" in one_line_error(r)
    monkeypatch.setattr(dec, "stage_result", real)
    r = runner.invoke(app, command)
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)
    assert report["resumed"] == 1 and report["kept"] + report["rejected"] == 2


def test_permission_denied_is_one_line(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "m.obj").write_text(CUBE_QUADS)
    if os.geteuid() == 0:
        # root ignores file modes; /sys refuses new directories even to root
        out = Path("/sys/meshgpt-permission-test")
        try:
            out.mkdir()
        except OSError as e:
            if e.errno not in (errno.EPERM, errno.EACCES, errno.EROFS):
                pytest.skip(f"no unwritable place for root here ({e})")
        else:
            out.rmdir()
            pytest.skip("running as root and /sys is writable: no unwritable place to test")
    else:
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        out = locked / "out"
    r = runner.invoke(app, ["decimate", str(src), "--out", str(out), "--no-progress"])
    assert r.exit_code == 1, r.output
    text = one_line_error(r)
    assert "not permitted" in text or "Permission denied" in text or "Read-only" in text, text
    assert str(out) in text


def test_cli_memory_and_source_face_options(tmp_path):
    r = runner.invoke(app, ["decimate", str(tmp_path), "--worker-memory", "1G"])
    assert r.exit_code == 2 and "at least 2048 MiB" in one_line_error(r)
    r = runner.invoke(app, ["decimate", str(tmp_path), "--worker-memory", "lots"])
    assert r.exit_code == 2 and "not a size" in " ".join(r.output.split())
    from meshgpt_data.cli import parse_memory

    assert parse_memory("8G") == 8 << 30 and parse_memory("512MiB") == 512 << 20
    assert parse_memory("0") == 0 and parse_memory("2.5g") == int(2.5 * (1 << 30))
    assert DecimateConfig().max_source_faces == 100_000 and DecimateConfig().worker_memory == 8 << 30
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match="max_source_faces"):
            DecimateConfig(max_source_faces=-1)
