"""Runs nobody has to babysit, through the CLI: retries when a limit is raised, incremental resume
(new, changed, removed models; incremental == fresh), unreadable and symlinked folders, log lines
without a terminal, SIGTERM, --plan, ambiguous synonyms, selection near the face limit, stats,
tokenize's spoiled faces, old datasets."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from conftest import fingerprint
from meshgpt_data.cli import app
from meshgpt_data.formats import spec as fmt
from test_bad_input import CUBE_QUADS
from test_obj_reading import l_prism

runner = CliRunner()
#: A quick sweep: these tests are about the plumbing, not the geometry.
QUICK = ["--angles", "1,30", "--hausdorff-samples", "200", "--shard-size", "2", "--up-axis", "z"]
CAPSH = shutil.which("capsh")


def slow_obj(lines: int = 1_500_000) -> bytes:
    """A 20-triangle strip followed by ``lines`` unused vertex lines: a few seconds to parse."""
    strip = [f"v {i // 2} {i % 2} 0" for i in range(22)]
    faces = [f"f {i + 1} {i + 2} {i + 3}" if i % 2 == 0 else f"f {i + 2} {i + 1} {i + 3}" for i in range(20)]
    return ("\n".join(strip) + "\n").encode() + b"v 0 0 0\n" * lines + ("\n".join(faces) + "\n").encode()


def tiny_tree(root: Path) -> Path:
    """Three categories of tiny models (a fraction of a second each) and one slow model."""
    for folder in ("a", "b", "c"):
        (root / folder).mkdir(parents=True)
    (root / "a" / "cube.obj").write_text(CUBE_QUADS)
    (root / "a" / "lprism.obj").write_text(l_prism())
    (root / "b" / "tall.obj").write_text(CUBE_QUADS.replace("1 1 1", "1 1 3").replace("0 1 1", "0 1 3"))
    (root / "b" / "wide.obj").write_text(l_prism(0.5))
    (root / "c" / "slow.obj").write_bytes(slow_obj())
    return root


def no_read_override(cmd: list[str]) -> list[str]:
    """``cmd`` without root's right to read what file modes forbid (capsh drops it); as is when
    not root."""
    if os.geteuid() != 0:
        return cmd
    import shlex

    return [CAPSH, "--drop=cap_dac_override,cap_dac_read_search", "--", "-c", shlex.join(cmd)]


def decimate(src, out, *extra, unprivileged=False, timeout=300) -> tuple[dict, str]:
    """The decimate CLI as its own process (stderr not a terminal); its JSON summary and stderr."""
    cmd = [sys.executable, "-m", "meshgpt_data.cli", "decimate", str(src), "--out", str(out), *QUICK,
           "--workers", "2", "--log-every", "1", "--json", *extra]
    if unprivileged:
        cmd = no_read_override(cmd)
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout), p.stderr


def needs_unprivileged():
    if os.geteuid() == 0 and not CAPSH:
        pytest.skip("running as root without capsh (Debian: libcap2-bin): root reads any folder")


def arrays(dataset: Path) -> dict:
    index = json.loads((dataset / "index.json").read_text())
    out = {}
    for entry in index["shards"]:
        group = zarr.open_group(str(dataset / entry["path"]), mode="r")
        out[entry["name"]] = {name: group[name][...] for name in group.array_keys()}
    return out


def assert_same_dataset(a: Path, b: Path) -> None:
    assert fingerprint(a) == fingerprint(b)
    arrays_a, arrays_b = arrays(a), arrays(b)
    assert arrays_a.keys() == arrays_b.keys()
    for shard in arrays_a:
        for name in arrays_a[shard]:
            assert np.array_equal(arrays_a[shard][name], arrays_b[shard][name]), (shard, name)


@pytest.mark.slow
def test_scenario_timeout_raise_add_change_unreadable(tmp_path):
    """The user guide's scenario (docs/shapenet_runs.md), end to end, with --overwrite never."""
    src, out = tiny_tree(tmp_path / "src"), tmp_path / "ds"
    # 1. a timeout too short for the slow model
    report, log = decimate(src, out, "--timeout", "1")
    assert report["rejection_counts"] == {"timeout": 1} and report["kept"] == 4
    assert "plan: 5 models in 3 shards; 0 done earlier; 5 to process (5 new" in log
    assert "decimate: 0/5 (0.0%)" in log and "decimate: 5/5 (100.0%)" in log
    assert "rejected 1 (timeout 1)" in log
    # the same command again: nothing to do (a timeout is not retried under the same limit)
    report, _ = decimate(src, out, "--timeout", "1")
    assert report["processed"] == 0 and report["resumed"] == 5 and report["shards_kept"] == 3
    # 2. a larger timeout: only the timed-out model is processed
    report, log = decimate(src, out, "--timeout", "120")
    assert (report["processed"], report["retried"], report["resumed"]) == (1, 1, 4)
    assert "timeout" not in report["rejection_counts"] and report["shards_written"] == 1
    shard = zarr.open_group(str(out / "shards" / "shard-00002.zarr"), mode="r").attrs
    limits = {r["id"]: (r["timeout"], r["run"]) for r in shard["run_records"]}
    assert limits["c/slow"] == (120.0, 2)  # the limit it ran under, per model
    assert "timeout" not in json.loads((out / "index.json").read_text())["config"]
    # 3. add a model and change a source: only those two are processed
    (src / "a" / "added.obj").write_text(l_prism(2.0))
    with open(src / "b" / "tall.obj", "a") as f:
        f.write("# re-exported\n")
    report, log = decimate(src, out, "--timeout", "120")
    assert (report["processed"], report["new"], report["changed"], report["resumed"]) == (2, 1, 1, 4)
    assert "2 to process (1 new, 1 changed, 0 retried)" in log
    # incremental == fresh, array for array
    report, _ = decimate(src, tmp_path / "fresh", "--timeout", "120")
    assert report["processed"] == 6
    assert_same_dataset(out, tmp_path / "fresh")
    # a touched file whose bytes did not change is hashed, not processed again
    os.utime(src / "a" / "cube.obj", ns=(1, 1))
    report, log = decimate(src, out, "--timeout", "120")
    assert report["processed"] == 0 and report["rehashed"] == 1
    # 4. one folder becomes unreadable: recorded, the run completes, its models are removed
    needs_unprivileged()
    (src / "b").chmod(0)
    try:
        report, log = decimate(src, out, "--timeout", "120", unprivileged=True)
        fresh, _ = decimate(src, tmp_path / "fresh2", "--timeout", "120", unprivileged=True)
    finally:
        (src / "b").chmod(0o755)
    unreadable = [r for r in report["rejections"] if r["reason"] == "unreadable"]
    assert [r["id"] for r in unreadable] == ["b"] and "cannot list the folder b/" in unreadable[0]["detail"]
    assert "Permission denied" in unreadable[0]["detail"]
    assert report["processed"] == 0 and sorted(report["removed_ids"]) == ["b/tall", "b/wide"]
    assert_same_dataset(out, tmp_path / "fresh2")


@pytest.mark.slow
def test_retry_option_and_limits_of_failures(tmp_path):
    """--retry reprocesses failures whatever the limits; retry rules per reason."""
    from meshgpt_data.decimate.config import DecimateConfig
    from meshgpt_data.decimate.stage import retry_reason
    from meshgpt_data.formats.results import ModelResult

    src = tmp_path / "src"
    (src / "c").mkdir(parents=True)
    (src / "c" / "slow.obj").write_bytes(slow_obj())
    out = tmp_path / "ds"
    decimate(src, out, "--timeout", "1")
    report, log = decimate(src, out, "--timeout", "1", "--retry", "timeout")
    assert (report["processed"], report["retried"]) == (1, 1) and report["rejection_counts"] == {"timeout": 1}
    r = runner.invoke(app, ["decimate", str(src), "--out", str(out), "--retry", "too_many_faces"])
    assert r.exit_code == 2 and "only timeout, crashed, worker_memory" in " ".join(r.output.split())

    def failed(reason, timeout=300.0, memory=4 << 30):
        return ModelResult("x", "", "x.obj", reason, "d", timeout=timeout, worker_memory=memory)

    config = DecimateConfig(timeout=300, worker_memory=8 << 30)
    assert retry_reason(failed("timeout", timeout=100), config, ())
    assert not retry_reason(failed("timeout", timeout=300), config, ())
    assert retry_reason(failed("worker_memory"), config, ()) and retry_reason(failed("crashed"), config, ())
    assert not retry_reason(failed("crashed", memory=0), config, ())  # no cap: memory did not cause it
    assert retry_reason(failed("crashed", memory=0), config, ("crashed",))
    assert retry_reason(failed("worker_memory", memory=8 << 30), DecimateConfig(worker_memory=0), ())
    assert not retry_reason(failed("too_many_faces"), config, ("timeout", "crashed"))


def children(pid: int) -> set[int]:
    out = set()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.add(int(entry.name))
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
def test_sigterm_says_so_and_stops_the_workers(tmp_path):
    src, out = tiny_tree(tmp_path / "src"), tmp_path / "ds"
    cmd = [sys.executable, "-m", "meshgpt_data.cli", "decimate", str(src), "--out", str(out), *QUICK,
           "--workers", "2", "--log-every", "1", "--timeout", "120"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(children(proc.pid)) < 3:  # two workers + the resource tracker
        time.sleep(0.1)
    time.sleep(1.0)  # the workers are busy (the slow model takes seconds)
    workers = children(proc.pid)
    assert len(workers) >= 2, workers
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)  # the parent only, as `kill PID` or a scheduler does
    _, stderr = proc.communicate(timeout=60)
    while any(alive(p) for p in workers) and time.monotonic() - t0 < 10:
        time.sleep(0.05)
    gone = time.monotonic() - t0
    assert proc.returncode == 143, stderr
    assert "terminated (SIGTERM): workers stopped; finished models are saved" in stderr
    assert not any(alive(p) for p in workers) and gone < 3.0, gone
    report, _ = decimate(src, out, "--timeout", "120")  # the same command finishes the run
    assert report["discovered"] == 5 and report["kept"] + report["rejected"] == 5


SHAPENET_TAXONOMY = [
    {"synsetId": "03261776", "name": "earphone,earpiece,headphone,phone", "children": []},
    {"synsetId": "04401088", "name": "telephone,phone,telephone set", "children": []},
    {"synsetId": "03001627", "name": "chair", "children": []},
]


def shapenet_tree(root: Path) -> Path:
    for synset in ("03261776", "04401088", "03001627"):
        for name in ("m1", "m2"):
            models = root / synset / name / "models"
            models.mkdir(parents=True)
            (models / "model_normalized.obj").write_text(CUBE_QUADS)
    (root / "taxonomy.json").write_text(json.dumps(SHAPENET_TAXONOMY))
    return root


def plan(src, out, *extra, unprivileged=False) -> dict:
    cmd = [sys.executable, "-m", "meshgpt_data.cli", "decimate", str(src), "--out", str(out), *QUICK,
           "--plan", "--json", *extra]
    p = subprocess.run(no_read_override(cmd) if unprivileged else cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def test_unreadable_folders_in_both_layouts_are_recorded(tmp_path):
    needs_unprivileged()
    root = shapenet_tree(tmp_path / "shapenet")
    (root / "04401088").chmod(0)  # a synset folder that cannot be listed
    (root / "03001627" / "m2").chmod(0)  # a model folder that cannot be entered
    folder = tmp_path / "plain"
    (folder / "ok").mkdir(parents=True)
    (folder / "ok" / "m.obj").write_text(CUBE_QUADS)
    (folder / "locked").mkdir()
    (folder / "locked" / "m.obj").write_text(CUBE_QUADS)
    (folder / "locked").chmod(0)
    os.symlink("..", folder / "ok" / "loop")  # a symlinked folder back to the root
    try:
        shapenet = plan(root, tmp_path / "o1", "--plan-sample", "0", unprivileged=True)
        plain = plan(folder, tmp_path / "o2", "--plan-sample", "0", unprivileged=True)
        r = subprocess.run(no_read_override([sys.executable, "-m", "meshgpt_data.cli", "decimate", str(root),
                           "--out", str(tmp_path / "o3"), *QUICK, "--workers", "1", "--json"]),
                           capture_output=True, text=True, timeout=300)
    finally:
        (root / "04401088").chmod(0o755)
        (root / "03001627" / "m2").chmod(0o755)
        (folder / "locked").chmod(0o755)
    assert shapenet["known_rejections"] == {"unreadable": 2}
    assert shapenet["categories"]["telephone"] == {"models": 1, "reuse": 0, "problem": 1, "to_process": 0}
    assert plain["known_rejections"] == {"linked_folder": 1, "unreadable": 1}
    assert r.returncode == 0, r.stderr  # the run completes
    rejections = {x["id"]: x for x in json.loads(r.stdout)["rejections"]}
    assert rejections["04401088"]["reason"] == "unreadable" and "04401088/" in rejections["04401088"]["detail"]
    assert rejections["03001627/m2"]["reason"] == "unreadable" and "Permission denied" in rejections["03001627/m2"]["detail"]
    assert "no permission to write" not in r.stderr


@pytest.mark.slow
def test_plan_writes_nothing_counts_and_estimates(tmp_path):
    src = tiny_tree(tmp_path / "src")
    (src / "c" / "slow.obj").unlink()
    (src / "c" / "x.obj").write_text(CUBE_QUADS)
    out = tmp_path / "ds"
    report = plan(src, out, "--plan-sample", "2")
    assert not out.exists()  # nothing written
    assert report["plan"]["to_process"] == 5 and report["plan"]["new"] == 5
    assert {c: v["models"] for c, v in report["categories"].items()} == {"a": 2, "b": 2, "c": 1}
    assert len(report["sample"]) == 2 and len({m["category"] for m in report["sample"]}) == 2
    est = report["estimate"]
    assert est["models"] == 5 and est["seconds_per_model_mean"] > 0
    assert est["wall_seconds"] == pytest.approx(est["cpu_seconds"] / report["workers"], abs=0.1)
    decimate(src, out, "--limit", "3")  # --limit spreads over the categories
    ids = {s["id"] for e in json.loads((out / "index.json").read_text())["shards"]
           for s in zarr.open_group(str(out / e["path"]), mode="r").attrs["sources"]}
    assert {i.split("/")[0] for i in ids} == {"a", "b", "c"}
    (src / "a" / "cube.obj").write_text(CUBE_QUADS + "f 1 2 3\n")
    report = plan(src, out, "--plan-sample", "0")
    assert report["plan"]["reused"] == 2 and report["plan"]["new"] == 2 and report["plan"]["changed"] == 1
    assert report["estimate"] is None and report["refusal"] == ""
    refused = plan(src, out, "--plan-sample", "0", "--delta", "0.02")  # what the run would say
    assert "different config (delta differ)" in refused["refusal"] and refused["plan"]["reused"] == 0
    r = runner.invoke(app, ["decimate", str(src), "--out", str(out), *QUICK, "--plan", "--plan-sample", "0"])
    assert r.exit_code == 0 and "2 done earlier" in r.output and "to process" in r.output


def test_ambiguous_synonym_is_an_error_listing_the_candidates(tmp_path):
    root = shapenet_tree(tmp_path / "src")
    r = runner.invoke(app, ["decimate", str(root), "--out", str(tmp_path / "o"), "--category", "phone"])
    text = " ".join(r.output.split())
    assert r.exit_code == 2 and "category 'phone' is ambiguous" in text
    assert "03261776 (earphone, earpiece, headphone, phone)" in text and "04401088 (telephone" in text
    report = plan(root, tmp_path / "o", "--category", "telephone", "--plan-sample", "0")
    assert list(report["categories"]) == ["telephone"]  # a first name picks its synset
    report = plan(root, tmp_path / "o", "--category", "04401088", "--category", "chair", "--plan-sample", "0")
    assert sorted(report["categories"]) == ["chair", "telephone"]


def test_selection_near_the_face_limit(monkeypatch):
    """The paper's rule rejects a model whose 6-face variant is within delta because a farther
    10-face variant is selected; the rejection says so; --select within-limit keeps it."""
    import trimesh

    from meshgpt_data.decimate import process
    from meshgpt_data.decimate.config import DecimateConfig
    from meshgpt_data.decimate.discovery import ModelEntry

    box = trimesh.creation.box((1.0, 1.0, 1.0))
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    distances = {6: 0.004, 10: 0.008}

    class Meter:
        def __init__(self, *args):
            pass

        def distance(self, vv, ff, stop_at=None):
            return distances[len(ff)]

    monkeypatch.setattr(process, "load_clean_mesh", lambda *a, **k: (v, f, (12, 8)))
    monkeypatch.setattr(process, "decimation_variants", lambda vv, ff, config, timings=None: [
        (0.0, v.astype("float32"), f.astype("int32")),
        (10.0, v.astype("float32"), f[:6].astype("int32")),
        (20.0, v.astype("float32"), f[:10].astype("int32")),
    ])
    monkeypatch.setattr(process.hausdorff, "HausdorffMeter", Meter)
    entry = ModelEntry("m", "", "m.obj", size=1, mtime_ns=1)
    paper = process.process_model(entry, "/", DecimateConfig(max_faces=8, reorient_source=False))
    assert paper.reason == "too_many_faces" and "--select within-limit keeps it" in paper.detail
    assert paper.within_delta == {"angle": 10.0, "faces": 6, "hausdorff": 0.004}
    assert paper.rejection()["within_delta"] == paper.within_delta
    kept = process.process_model(entry, "/", DecimateConfig(max_faces=8, reorient_source=False, selection="within-limit"))
    assert kept.kept and len(kept.variants[0].faces) == 6 and kept.variants[0].hausdorff == 0.004
    assert {len(x.faces) for x in kept.variants} == {6}  # the original (12 faces) is over the limit
    with pytest.raises(ValueError, match="selection must be one of"):
        DecimateConfig(selection="smallest")


def test_stats_shows_time_by_stage_slowest_models_and_the_selection_counts(tmp_path):
    from meshgpt_data.formats.results import ModelResult, Variant
    from meshgpt_data.formats.writer import write_shard

    box_v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    four = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int32)
    kept = ModelResult("k", "c", "k.obj", source_faces=4, source_vertices=4,
                       variants=[Variant(5.0, 0.008, box_v, four), Variant(2.0, 0.002, box_v, four[:3])],
                       timings={"load": 0.5, "dissolve": 2.0, "hausdorff": 1.0, "total": 3.5})
    rejected = ModelResult("r", "c", "r.obj", "too_many_faces", "…", within_delta={"angle": 3.0, "faces": 700, "hausdorff": 0.005},
                           timings={"load": 0.1, "dissolve": 7.0, "hausdorff": 0.4, "total": 7.5})
    missing = ModelResult("z", "c", "z.obj", "missing", "z.obj is not found")
    ds = tmp_path / "ds"
    (ds / "shards").mkdir(parents=True)
    entry = write_shard(ds / "shards", "shard-00000", [kept, rejected, missing])
    (ds / "index.json").write_text(json.dumps({"format": fmt.FORMAT_NAME, "version": fmt.FORMAT_VERSION,
                                               "config": {"selection": "paper"}, "shards": [entry]}))
    r = runner.invoke(app, ["stats", str(ds), "--json"])
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)
    assert report["time_by_stage"]["dissolve"]["seconds"] == pytest.approx(9.0)
    assert report["time_by_stage"]["dissolve"]["share"] == pytest.approx(9.0 / 11.0, abs=1e-4)
    assert [m["id"] for m in report["slowest"]] == ["r", "k"] and report["slowest"][0]["outcome"] == "too_many_faces"
    assert report["models_timed"] == 2 and report["models_without_worker"] == 1
    assert report["selection"] == {"rule": "paper", "kept": 1, "rejected_with_variant_within_delta_and_limit": 1,
                                   "kept_with_fewer_faces_variant_within_delta": 1}
    r = runner.invoke(app, ["stats", str(ds)])
    assert r.exit_code == 0 and "dissolve" in r.output and "slowest models" in r.output


def independent_defects(vertices, faces, levels=128):
    """Zero-area and flipped faces under 7-bit discretization, computed here without the library."""
    q = np.clip(np.floor((vertices.astype(np.float64) + 0.5) * levels), 0, levels - 1).astype(np.int64)
    zero = flipped = 0
    for a, b, c in faces:
        qa, qb, qc = q[a], q[b], q[c]
        if (qa == qb).all() or (qb == qc).all() or (qa == qc).all():
            continue
        nq = np.cross(qb - qa, qc - qa)
        if not nq.any():
            zero += 1
        elif nq @ np.cross(vertices[b] - vertices[a], vertices[c] - vertices[a]).astype(np.float64) < 0:
            flipped += 1
    return zero, flipped


def test_tokenize_counts_and_drops_spoiled_faces(decimated, tmp_path):
    from meshgpt_data.formats.decimated import DecimatedDataset
    from meshgpt_data.formats.tokenized import TokenizedDataset

    zero = flipped = 0
    for model in DecimatedDataset(decimated):
        for v in model.variants:
            z, f = independent_defects(v.vertices, v.faces)
            zero, flipped = zero + z, flipped + f
    r = runner.invoke(app, ["tokenize", str(decimated), "--out", str(tmp_path / "keep"), "--json", "--log-every", "1"])
    assert r.exit_code == 0, r.output
    faces = json.loads(r.stdout)["faces"]
    assert (faces["faces_zero_area"], faces["faces_flipped"]) == (zero, flipped) and zero > 0
    assert faces["faces_dropped"] == 0 and "tokenize: " in r.output  # a progress line without a terminal
    r = runner.invoke(app, ["tokenize", str(decimated), "--out", str(tmp_path / "drop"), "--json",
                            "--drop-faces", "zero-area,flipped"])
    assert r.exit_code == 0, r.output
    dropped = json.loads(r.stdout)["faces"]
    assert dropped["faces_dropped"] == zero + flipped and dropped["faces"] < faces["faces"]
    for mesh in TokenizedDataset(tmp_path / "drop", variant="all"):
        q = mesh.vertices.astype(np.int64)
        t = q[mesh.faces]
        assert np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]).any(axis=1).all()  # no zero-area face left
    index = json.loads((tmp_path / "drop" / "index.json").read_text())
    assert index["config"]["drop_faces"] == ["flipped", "zero_area"]
    # the training loader's augmented draws (discretized again from the float meshes) follow it
    from meshgpt_model.train.data import MeshTokenDataset

    loader = MeshTokenDataset(tmp_path / "drop", variant="all", augment=True)
    for i in range(len(loader)):
        item = loader[i]
        t = item["vertices"][item["faces"]]
        assert np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]).any(axis=1).all(), i
    r = runner.invoke(app, ["stats", str(tmp_path / "keep")])
    assert r.exit_code == 0 and "zero-area" in r.output
    r = runner.invoke(app, ["tokenize", str(decimated), "--out", str(tmp_path / "x"), "--drop-faces", "holes"])
    assert r.exit_code == 2 and "drop_faces" in r.output


def test_a_version_1_dataset_is_read_but_not_resumed(decimated, sample_tree, tmp_path):
    from meshgpt_data.formats.decimated import DecimatedDataset

    old = tmp_path / "v1"
    shutil.copytree(decimated, old)
    index = json.loads((old / "index.json").read_text())
    index["version"] = 1
    (old / "index.json").write_text(json.dumps(index))
    for entry in index["shards"]:
        group = zarr.open_group(str(old / entry["path"]), mode="r+")
        attrs = {k: v for k, v in group.attrs.items() if k not in ("sources", "run_records")}
        group.attrs.clear()
        group.attrs.update({**attrs, "version": 1})
    assert len(DecimatedDataset(old)) == len(DecimatedDataset(decimated))  # still read
    r = runner.invoke(app, ["decimate", str(sample_tree), "--out", str(old)])
    text = " ".join(r.output.split())
    assert r.exit_code == 2 and "format version 1" in text and "--overwrite" in text
    assert "discover:" not in text  # refused before the tree is walked


def test_folders_listed_but_not_entered_are_recorded(tmp_path):
    """A folder with read but no search permission (``chmod 644``) can be listed, but nothing in
    it can be examined: one ``unreadable`` record, in both layouts, and discovery goes on."""
    needs_unprivileged()
    root = shapenet_tree(tmp_path / "shapenet")
    folder = tmp_path / "plain"
    for sub in ("ok", "locked", "locked/deeper"):
        (folder / sub).mkdir(parents=True)
        (folder / sub / "m.obj").write_text(CUBE_QUADS)
    locked = [root / "04401088", folder / "locked"]
    for path in locked:
        path.chmod(0o644)
    try:
        shapenet = plan(root, tmp_path / "o1", "--plan-sample", "0", unprivileged=True)
        plain = plan(folder, tmp_path / "o2", "--plan-sample", "0", unprivileged=True)
        chosen = plan(folder, tmp_path / "o2", "--plan-sample", "0", "--category", "locked", unprivileged=True)
    finally:
        for path in locked:
            path.chmod(0o755)
    assert shapenet["known_rejections"] == {"unreadable": 1}
    assert shapenet["categories"]["telephone"] == {"models": 1, "reuse": 0, "problem": 1, "to_process": 0}
    assert shapenet["categories"]["chair"]["to_process"] == 2
    # one record for the folder, none for the file and the subfolder it hides
    assert plain["plan"]["models"] == 2 and plain["known_rejections"] == {"unreadable": 1}
    assert plain["categories"]["locked"] == {"models": 1, "reuse": 0, "problem": 1, "to_process": 0}
    assert chosen["known_rejections"] == {"unreadable": 1}  # the folder's record is of its category


def test_a_source_unreadable_when_processed_is_processed_once_readable(tmp_path):
    """A file discovery can stat but the worker cannot open (no read permission) leaves a result
    made from no bytes; once readable (chmod keeps size and mtime) it is processed again."""
    from meshgpt_data.decimate.config import DecimateConfig
    from meshgpt_data.decimate.discovery import discover
    from meshgpt_data.decimate.stage import decide
    from meshgpt_data.formats.results import ModelResult

    (tmp_path / "m.obj").write_text(CUBE_QUADS)
    entry = discover(tmp_path)[0]
    failed = ModelResult(entry.id, entry.category, entry.path, "unreadable", "cannot open m.obj: Permission denied",
                         source_size=entry.size, source_mtime_ns=entry.mtime_ns)
    assert decide(entry, failed, DecimateConfig(), (), tmp_path) == ("changed", False)
    (tmp_path / "m.obj").chmod(0)
    if os.geteuid() != 0:  # still unreadable: reused, not processed on every run
        assert decide(entry, failed, DecimateConfig(), (), tmp_path) == ("reuse", False)



@pytest.mark.slow
def test_kill_9_during_an_incremental_run_then_rerun_equals_fresh(tmp_path):
    """An added model shifts every shard: the run carries the reused models over into staging,
    writes the shards made only of them, and is killed (SIGKILL, main process) while the new
    model is processed. With the added model gone again, the rerun needs no worker and gives
    the first run's dataset, array for array (the model killed in flight left no record)."""
    src = tiny_tree(tmp_path / "src")
    (src / "c" / "slow.obj").write_text(CUBE_QUADS)  # nothing slow needed here
    ref = tmp_path / "ref"
    decimate(src, ref)
    out = tmp_path / "ds"
    shutil.copytree(ref, out)
    (src / "a" / "a_killrun.obj").write_text(CUBE_QUADS)  # first in id order
    script = (
        "import sys; sys.path.insert(0, sys.argv[1]);"
        "from faults import kill_run;"
        "from meshgpt_data.decimate.config import DecimateConfig;"
        "from meshgpt_data.decimate.stage import decimate_tree;"
        "config = DecimateConfig(angles=(1.0, 30.0), hausdorff_samples=200, shard_size=2, up_axis='z');"
        "decimate_tree(sys.argv[2], sys.argv[3], config, workers=1, worker_fn=kill_run)"
    )
    proc = subprocess.Popen([sys.executable, "-c", script, str(Path(__file__).resolve().parents[1]), str(src), str(out)],
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        proc.wait(timeout=120)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the orphaned worker
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read()
    index = json.loads((out / "index.json").read_text())
    # shards 1 and 2 (reused models only) are written; a/cube waits in staging for shard 0
    assert [s["name"] for s in index["shards"]] == ["shard-00001", "shard-00002"] and not index["complete"]
    assert (out / "staging" / fmt.staged_name("a/cube")).is_file()
    (src / "a" / "a_killrun.obj").unlink()
    report, _ = decimate(src, out)
    assert report["processed"] == 0 and report["resumed"] == 5 and report["removed_ids"] == []
    assert_same_dataset(out, ref)
    # a staged file torn by kill -9 mid-write (its temporary name) goes when the dataset is opened
    from meshgpt_data.formats.writer import DatasetDir

    (out / "staging").mkdir(exist_ok=True)
    torn = out / "staging" / f".{fmt.staged_name('a/cube')}.x1y2.tmp"
    torn.write_bytes(b"half")
    DatasetDir(out, json.loads((out / "index.json").read_text())).close()
    assert not torn.exists()
