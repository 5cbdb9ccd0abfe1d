"""Shape metrics: Chamfer against brute force, MMD/COV/1-NNA against their definitions, sanity
cases, loaders, novelty, and the CLI."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from meshgpt_data.formats.tokenized import TokenizedDataset
from meshgpt_data.mesh.quantize import dequantize
from meshgpt_data.mesh.reading import obj_text
from meshgpt_model.cli import app
from meshgpt_model.evaluate import shape_metrics as sm

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def clouds(n, p, seed, offset=0.0, scale=1.0):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, p, 3)) * scale + offset).astype(np.float32)


# --------------------------------------------------------------------------- Chamfer


@pytest.mark.parametrize("tile_bytes", [None, 3000, 40_000])
def test_chamfer_matrix_matches_brute_force(tile_bytes):
    a, b = clouds(4, 97, 0), clouds(5, 131, 1, offset=0.3)  # uneven sizes: partial tiles
    got = sm.chamfer_matrix(a, b, tile_bytes=tile_bytes, progress=False)
    want = np.array([[sm.chamfer_reference(x, y) for y in b] for x in a])
    np.testing.assert_allclose(got, want, rtol=2e-5)


def test_chamfer_matrix_symmetric_mode_equals_full():
    a = clouds(6, 80, 2)
    full = sm.chamfer_matrix(a, a, progress=False)
    sym = sm.chamfer_matrix(a, None, progress=False)
    assert np.all(np.diag(sym) == 0)
    np.testing.assert_allclose(sym, sym.T)
    off = ~np.eye(6, dtype=bool)
    np.testing.assert_allclose(sym[off], full[off], rtol=1e-6)
    assert np.abs(np.diag(full)).max() < 1e-6  # a cloud to itself, up to float32 rounding


def test_chamfer_is_translation_invariant_and_precise_far_from_origin():
    """A common offset is removed before the float32 expansion, so far-away sets stay precise."""
    a, b = clouds(3, 200, 3, scale=0.05), clouds(3, 200, 4, scale=0.05)
    near = sm.chamfer_matrix(a, b, progress=False)
    far = sm.chamfer_matrix(a + 100.0, b + 100.0, progress=False)
    want = np.array([[sm.chamfer_reference(x, y) for y in b] for x in a])
    np.testing.assert_allclose(near, want, rtol=1e-4)
    np.testing.assert_allclose(far, want, rtol=1e-3)


def test_chamfer_figures_do_not_depend_on_tile_size_at_2048_points():
    a, b = clouds(2, 2048, 5, scale=0.2), clouds(3, 2048, 6, scale=0.2)
    small = sm.chamfer_matrix(a, b, tile_bytes=1 << 18, progress=False)
    big = sm.chamfer_matrix(a, b, tile_bytes=1 << 28, progress=False)
    np.testing.assert_allclose(small, big, rtol=1e-6)


def test_chamfer_keeps_full_float32_even_if_the_process_asked_for_tf32():
    a, b = clouds(2, 300, 15, scale=0.1), clouds(2, 300, 16, scale=0.1)
    want = sm.chamfer_matrix(a, b, progress=False)
    previous = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision("high")
    try:
        np.testing.assert_array_equal(sm.chamfer_matrix(a, b, progress=False), want)
        assert torch.get_float32_matmul_precision() == "high"  # restored afterwards
    finally:
        torch.set_float32_matmul_precision(previous)


@CUDA
@pytest.mark.gpu
def test_chamfer_cuda_matches_cpu():
    a, b = clouds(5, 2048, 7, scale=0.2), clouds(6, 2048, 8, scale=0.2)
    np.testing.assert_allclose(sm.chamfer_matrix(a, b, device="cuda", progress=False),
                               sm.chamfer_matrix(a, b, device="cpu", progress=False), rtol=1e-5)


# --------------------------------------------------------------------------- metrics


def brute_metrics(gen, ref):
    """The appendix definitions, literally, with the brute-force Chamfer distance."""
    d = sm.chamfer_reference
    mmd = np.mean([min(d(x, y) for x in gen) for y in ref])
    matched = {int(np.argmin([d(x, y) for y in ref])) for x in gen}
    cov = len(matched) / len(ref)
    union = [(x, "g", i) for i, x in enumerate(gen)] + [(y, "r", j) for j, y in enumerate(ref)]
    right = 0
    for s, (x, label, i) in enumerate(union):
        own = [d(x, k) for t, (k, lab, _) in enumerate(union) if lab == label and t != s]
        other = [d(x, k) for k, lab, _ in union if lab != label]
        right += bool(own) and min(own) < min(other)
    return {"mmd": mmd, "cov": cov, "1nna": right / len(union)}


def test_metrics_match_the_definitions_on_small_sets():
    rng = np.random.default_rng(9)
    gen = clouds(5, 60, 10) * rng.uniform(0.5, 1.5, size=(5, 1, 3)).astype(np.float32)
    ref = clouds(7, 50, 11) * rng.uniform(0.5, 1.5, size=(7, 1, 3)).astype(np.float32)
    got = sm.metrics_from_distances(sm.chamfer_matrix(gen, ref, progress=False),
                                    sm.chamfer_matrix(gen, None, progress=False),
                                    sm.chamfer_matrix(ref, None, progress=False))
    want = brute_metrics(gen, ref)
    assert got["mmd"] == pytest.approx(want["mmd"], rel=1e-5)
    assert got["cov"] == want["cov"]
    assert got["1nna"] == want["1nna"]


def test_a_set_against_itself_gives_mmd_zero_and_full_coverage():
    a = clouds(6, 100, 12)
    d = sm.chamfer_matrix(a, a, progress=False)
    d_self = sm.chamfer_matrix(a, None, progress=False)
    m = sm.metrics_from_distances(d, d_self, d_self)
    assert m["mmd"] < 1e-6
    assert m["cov"] == 1.0
    assert m["1nna"] == 0.0  # every shape's nearest is its copy in the other set (ties go there)


def test_well_separated_sets_give_1nna_100():
    gen, ref = clouds(5, 100, 13, scale=0.1), clouds(6, 100, 14, offset=5.0, scale=0.1)
    m = sm.metrics_from_distances(sm.chamfer_matrix(gen, ref, progress=False),
                                  sm.chamfer_matrix(gen, None, progress=False),
                                  sm.chamfer_matrix(ref, None, progress=False))
    assert m["1nna"] == 1.0
    assert m["cov"] == pytest.approx(1 / 6)  # every generated shape matches the same nearest one


# --------------------------------------------------------------------------- points


def box(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    v = lo + corners * (hi - lo)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


def test_surface_points_are_uniform_by_area_and_seeded():
    # two triangles, areas 3 : 1, far apart
    v = np.array([[0, 0, 0], [3, 0, 0], [0, 1, 0], [10, 0, 0], [11, 0, 0], [10, 1, 0]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    p = sm.surface_points(v, f, 20000, seed=1)
    assert p.shape == (20000, 3) and p.dtype == np.float32
    assert (p[:, 0] < 5).mean() == pytest.approx(0.75, abs=0.015)
    np.testing.assert_array_equal(p, sm.surface_points(v, f, 20000, seed=1))
    assert not np.array_equal(p, sm.surface_points(v, f, 20000, seed=2))


def test_surface_points_reject_unsampleable_meshes():
    v, f = box([0, 0, 0], [1, 1, 1])
    with pytest.raises(ValueError, match="no faces"):
        sm.surface_points(v, f[:0])
    with pytest.raises(ValueError, match="zero surface area"):
        sm.surface_points(np.zeros((3, 3)), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="outside"):
        sm.surface_points(v, np.array([[0, 1, 99]]))


def test_normalizations():
    v, _ = box([1, 2, 3], [3, 3, 7])
    n = sm.normalize_vertices(v, "longest-side")
    np.testing.assert_allclose(n.min(0), [-0.25, -0.125, -0.5])
    np.testing.assert_allclose(n.max(0), [0.25, 0.125, 0.5])
    c = sm.normalize_vertices(v, "per-axis")
    np.testing.assert_allclose(c.min(0), 0)
    np.testing.assert_allclose(c.max(0), 1)
    np.testing.assert_array_equal(sm.normalize_vertices(v, "none"), v)
    with pytest.raises(ValueError):
        sm.normalize_vertices(v, "sphere")


def test_point_set_seeds_follow_the_content_not_the_name_or_order():
    v, f = box([0, 0, 0], [1, 2, 3])
    items = [("a.obj", "x", v, f), ("b.obj", "x", v * 2, f)]
    one = sm.build_point_set(items, 256, progress=False)
    two = sm.build_point_set([("renamed.obj", "x", v * 2, f), ("z.obj", "y", v, f)], 256, progress=False)
    np.testing.assert_array_equal(one.points, two.points[::-1])
    # b is a scaled copy of a: after normalisation the surfaces are equal, but the arrays (seeds)
    # differ, so the clouds are two samplings of one surface: close, not equal
    assert not np.array_equal(one.points[0], one.points[1])
    other = sm.build_point_set([("c.obj", "x", *box([0, 0, 0], [3, 1, 1]))], 256, progress=False)
    d = sm.chamfer_matrix(one.points, other.points, progress=False)[:, 0]
    same = sm.chamfer_matrix(one.points[:1], one.points[1:], progress=False)[0, 0]
    assert same < 0.25 * d.min()


# --------------------------------------------------------------------------- end to end


def write_obj(path: Path, v, f, exact: bool = False):
    path.parent.mkdir(parents=True, exist_ok=True)
    if exact:  # every float digit, so the file reads back bit-identical
        text = "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in np.asarray(v, np.float64).tolist())
        text += "".join(f"f {a} {b} {c}\n" for a, b, c in (np.asarray(f) + 1).tolist())
        path.write_text(text)
    else:
        path.write_text(obj_text(v, f))


def export_split(tokenized: Path, out: Path, split: str | None, by: str = "category", exact: bool = False) -> int:
    """Write a dataset's selected meshes as OBJ in the canonical frame, one folder per category."""
    ds = TokenizedDataset(tokenized, split=split)
    for mesh in ds:
        folder = mesh.category if by == "category" else mesh.id.split("/")[0]
        write_obj(out / folder / f"{mesh.id.split('/')[-1]}.obj", dequantize(mesh.vertices, ds.levels), mesh.faces,
                  exact)
    return len(ds)


@pytest.mark.slow
def test_dataset_against_itself_end_to_end(tokenized, tmp_path):
    n = export_split(tokenized, tmp_path / "samples", None, by="synset", exact=True)  # synset folders -> names
    report = sm.evaluate_generation(tmp_path / "samples", tokenized, split=None, progress=False)
    out = report.to_dict()
    assert out["generated"] == out["reference"] == n
    assert out["mmd"] < 1e-4 and out["cov"] == 100.0  # identical clouds: 0 up to float32 rounding
    assert out["1nna"] == 0.0
    ds = TokenizedDataset(tokenized)
    assert set(out["categories"]) == set(ds.model_categories)
    for row in out["categories"].values():
        assert row["cov"] == 100.0
    faces = [len(m.faces) for m in ds]
    assert out["mean_faces"] == pytest.approx(np.mean(faces))
    assert out["invalid_samples"] == [] and out["unmatched_categories"] == []
    # OBJ text at 7 significant digits: same surfaces, other seeds -> the sampling noise floor
    export_split(tokenized, tmp_path / "rounded", None)
    floor = sm.evaluate_generation(tmp_path / "rounded", tokenized, split=None, progress=False).overall
    assert 0 < floor["mmd"] < 1.0 and floor["cov"] == 100.0


def test_distinct_shape_families_are_told_apart(tokenized, tmp_path):
    """Flat plates against the sample furniture: 1-NNA 100 %."""
    rng = np.random.default_rng(0)
    for i in range(6):
        v, f = box([0, 0, 0], [1, rng.uniform(0.8, 1.0), 0.02])
        write_obj(tmp_path / "plates" / f"plate{i}.obj", v, f)
    report = sm.evaluate_generation(tmp_path / "plates", tokenized, split=None, progress=False)
    assert report.overall["1nna"] == 100.0
    assert report.overall["mean_vertices"] == 8 and report.overall["mean_faces"] == 12


def test_bad_samples_are_recorded_not_fatal(tokenized, tmp_path):
    export_split(tokenized, tmp_path / "s", "test")
    (tmp_path / "s" / "chair" / "empty.obj").write_text("")
    write_obj(tmp_path / "s" / "chair" / "flat.obj", np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]), np.array([[0, 1, 2]]))
    write_obj(tmp_path / "s" / "sofa" / "sofa.obj", *box([0, 0, 0], [2, 1, 1]))
    report = sm.evaluate_generation(tmp_path / "s", tokenized, split="test", progress=False)
    reasons = {r["key"]: r["reason"] for r in report.invalid_samples}
    assert set(reasons) == {"chair/empty.obj", "chair/flat.obj"}
    assert "zero surface area" in reasons["chair/flat.obj"]
    assert report.unmatched_categories == ["sofa"]
    assert "sofa" not in report.categories


def test_y_up_samples_are_rotated(tmp_path):
    v, f = box([0, 0, 0], [1, 3, 2])  # tallest along y
    write_obj(tmp_path / "a.obj", v, f)
    (_, _, vz, _), = sm.sample_items(tmp_path, up_axis="y")
    assert np.ptp(vz, axis=0).argmax() == 2


@pytest.mark.slow
def test_novelty_writes_neighbours_histogram_and_strips(tokenized, tmp_path):
    export_split(tokenized, tmp_path / "gen", "train")
    result = sm.novelty(tmp_path / "gen", tokenized, tmp_path / "nov", k=3, strip_size=64, progress=False)
    ds = TokenizedDataset(tokenized, split="train")
    assert len(result["samples"]) == len(ds)
    for rec in result["samples"]:
        d = [nb["chamfer"] for nb in rec["nearest"]]
        assert len(d) == 3 and d == sorted(d)
        # a training shape is its own nearest neighbour
        assert rec["nearest"][0]["id"].split("/")[-1] == Path(rec["sample"]).stem
        assert (tmp_path / "nov" / "strips" / (rec["sample"] + ".png")).exists()
    assert json.loads((tmp_path / "nov" / "novelty.json").read_text()) == result
    assert (tmp_path / "nov" / "novelty_hist.png").stat().st_size > 1000
    assert result["settings"]["normalization"].startswith("per-axis")


def test_cli_evaluate_generation_json_and_table(tokenized, tmp_path):
    export_split(tokenized, tmp_path / "samples", "test")
    table = tmp_path / "table.md"
    r = CliRunner().invoke(app, ["evaluate", "generation", "--samples", str(tmp_path / "samples"),
                                 "--reference", str(tokenized), "--split", "test", "--json", "--table", str(table)])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    for key in ("mmd", "cov", "1nna", "mean_vertices", "mean_faces", "categories"):
        assert key in out
    text = table.read_text()
    assert "| Class | Method | COV ↑ | MMD ↓ | 1-NNA |" in text
    for cat, row in out["categories"].items():
        assert f"| {cat.capitalize()} |" in text and f"{row['cov']:.2f}" in text


def test_cli_evaluate_generation_errors(tokenized, tmp_path):
    (tmp_path / "none").mkdir()
    r = CliRunner().invoke(app, ["evaluate", "generation", "--samples", str(tmp_path / "none"),
                                 "--reference", str(tokenized)])
    assert r.exit_code == 2 and "no mesh files" in r.output
    export_split(tokenized, tmp_path / "s", "test")
    r = CliRunner().invoke(app, ["evaluate", "generation", "--samples", str(tmp_path / "s"),
                                 "--reference", str(tokenized), "--category", "sofa"])
    assert r.exit_code == 2 and "no meshes" in r.output


def test_cli_evaluate_novelty_json_without_strips(tokenized, tmp_path):
    export_split(tokenized, tmp_path / "gen", "test")
    r = CliRunner().invoke(app, ["evaluate", "novelty", "--samples", str(tmp_path / "gen"), "--train", str(tokenized),
                                 "--out", str(tmp_path / "nov"), "--k", "2", "--no-strips", "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    saved = json.loads((tmp_path / "nov" / "novelty.json").read_text())
    assert summary["samples"] == len(saved["samples"]) == len(TokenizedDataset(tokenized, split="test"))
    assert summary["nearest_chamfer"] == saved["nearest_chamfer"]
    assert all(len(rec["nearest"]) == 2 for rec in saved["samples"])
    assert not (tmp_path / "nov" / "strips").exists()
    # test shapes are not in the train split: their nearest training shape is at a real distance
    assert saved["nearest_chamfer"]["min"] > 1e-4


# --------------------------------------------------------------------------- review regressions


def test_far_apart_shapes_keep_precision():
    """Each query is centred on itself: shapes 1000 units from the origin (normalisation none)."""
    near, far = clouds(2, 300, 17, scale=0.05), clouds(2, 300, 18, offset=1000.0, scale=0.05)
    both = np.concatenate([near, far + np.float32(0.01)])
    got = sm.chamfer_matrix(both, None, progress=False)
    want = np.array([[sm.chamfer_reference(x, y) if i != j else 0 for j, y in enumerate(both)]
                     for i, x in enumerate(both)])
    np.testing.assert_allclose(got, want, rtol=1e-4)


def test_unreferenced_vertices_do_not_set_the_box_or_count(tmp_path):
    v, f = box([0, 0, 0], [1, 2, 3])
    stray = np.vstack([v, [[1e6, 1e6, 1e6]], [[np.nan, 0, 0]]])
    clean = sm.build_point_set([("a", "x", v, f)], 256, progress=False)
    dirty = sm.build_point_set([("a", "x", stray, f)], 256, progress=False)
    np.testing.assert_array_equal(clean.points, dirty.points)
    assert dirty.vertices.tolist() == [8] and dirty.invalid == []


def test_odd_files_are_recorded(tmp_path):
    (tmp_path / "two_coords.obj").write_text("v 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    write_obj(tmp_path / "ok.obj", *box([0, 0, 0], [1, 1, 1]))
    items = list(sm.sample_items(tmp_path))
    assert [len(item) for item in items] == [4, 3]  # ok.obj sampled, two_coords.obj an error item
    assert items[1][0] == "two_coords.obj"


def test_cli_errors_are_messages_not_tracebacks(tokenized, tmp_path):
    export_split(tokenized, tmp_path / "s", "test")
    runner = CliRunner()
    base = ["evaluate", "generation", "--samples", str(tmp_path / "s")]
    r = runner.invoke(app, base + ["--reference", str(tmp_path / "s")])  # not a dataset
    assert r.exit_code == 2 and "error:" in r.output and r.exception.__class__ is SystemExit
    r = runner.invoke(app, base + ["--reference", str(tokenized), "--device", "tpu"])
    assert r.exit_code == 2 and "device" in r.output
    if not torch.cuda.is_available():
        r = runner.invoke(app, base + ["--reference", str(tokenized), "--device", "cuda"])
        assert r.exit_code == 2 and "CUDA" in r.output
    (tmp_path / "file").write_text("")
    r = runner.invoke(app, base + ["--reference", str(tokenized), "--table", str(tmp_path / "file" / "t.md")])
    assert r.exit_code == 2 and "error:" in r.output
    r = runner.invoke(app, ["evaluate", "novelty", "--samples", str(tmp_path / "s"), "--train", str(tmp_path),
                            "--out", str(tmp_path / "n")])
    assert r.exit_code == 2 and "error:" in r.output


def test_strips_of_same_named_files_do_not_collide(tokenized, tmp_path):
    v, f = box([0, 0, 0], [1, 2, 3])
    write_obj(tmp_path / "gen" / "a.obj", v, f)
    import trimesh

    trimesh.Trimesh(*box([0, 0, 0], [3, 1, 1]), process=False).export(tmp_path / "gen" / "a.ply")
    sm.novelty(tmp_path / "gen", tokenized, tmp_path / "nov", k=1, strip_size=32, progress=False)
    assert sorted(p.name for p in (tmp_path / "nov" / "strips").iterdir()) == ["a.obj.png", "a.ply.png"]


def test_two_stage_nearest_neighbours_match_the_exhaustive_search():
    rng = np.random.default_rng(3)
    # 40 "shapes": noisy copies of 8 base clouds, so each has close and far neighbours.
    base = rng.random((8, 1024, 3))
    clouds = np.concatenate([base + rng.normal(0, s, base.shape) for s in (0.002, 0.01, 0.03, 0.05, 0.08)])
    clouds = clouds[rng.permutation(len(clouds))].astype(np.float32)
    queries = (base[[1, 4]] + rng.normal(0, 0.02, (2, 1024, 3))).astype(np.float32)
    d_all, i_all = sm.nearest_references(queries, clouds, k=3, progress=False)
    full = sm.chamfer_matrix(queries, clouds, progress=False)
    assert np.array_equal(i_all, np.argsort(full, 1, kind="stable")[:, :3])
    d_two, i_two = sm.nearest_references(queries, clouds, k=3, candidates=8, coarse_points=128, progress=False)
    assert np.array_equal(i_two, i_all) and np.allclose(d_two, d_all)
    # Within one set: a cloud is not its own neighbour, in either search.
    d_self, i_self = sm.nearest_references(clouds, None, k=2, progress=False)
    assert not (i_self == np.arange(len(clouds))[:, None]).any()
    d_s2, i_s2 = sm.nearest_references(clouds, None, k=2, candidates=6, coarse_points=128, progress=False)
    assert np.array_equal(i_s2, i_self) and np.allclose(d_s2, d_self)
