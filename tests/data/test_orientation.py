"""Orientation survives decimation: the source's winding is made consistent, Blender's output
gets it back, and every stored variant agrees with the source (checked by trimesh)."""

import bmesh
import numpy as np
import pytest
import trimesh
from trimesh.proximity import closest_point

from typer.testing import CliRunner

from conftest import PYMESHLAB_MESHES, SMALL_SWEEP
from meshgpt_data.blender import dissolve
from meshgpt_data.cli import app
from meshgpt_data.decimate import process
from meshgpt_data.decimate.config import DecimateConfig
from meshgpt_data.decimate.discovery import discover
from meshgpt_data.decimate.process import process_model
from meshgpt_data.formats.decimated import DecimatedDataset
from meshgpt_data.mesh.geometry import clean_mesh, make_winding_consistent
from meshgpt_data.mesh.reading import load_clean_mesh

#: Where the checker looks under each face: centroid, near each corner, between (not the points
#: the code under test uses).
BARY = np.array(
    [[1 / 3] * 3, [0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.1, 0.8],
     [0.6, 0.2, 0.2], [0.2, 0.6, 0.2], [0.2, 0.2, 0.6]]
)


def agreement(source_v, source_f, v, f) -> float:
    """Area share of the faces of (v, f) wound like the source surface under them: by trimesh's
    exact closest-point query, a face agrees when the mean cosine between its normal and the
    normals of the source faces nearest to 7 points spread over it is positive."""
    src = trimesh.Trimesh(np.asarray(source_v, float), np.asarray(source_f), process=False)
    tri = np.asarray(v, float)[np.asarray(f)]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(n, axis=1)
    n = n / np.maximum(area, 1e-30)[:, None]
    _, _, nearest = closest_point(src, np.einsum("kc,fcd->fkd", BARY, tri).reshape(-1, 3))
    vote = (np.repeat(n, len(BARY), 0) * src.face_normals[nearest]).sum(1).reshape(len(tri), -1)
    return float(area[vote.mean(1) > 0].sum() / area.sum())


def canonical_cycles(faces):
    """Each face rotated so that its smallest index comes first: equal rows = same winding."""
    faces = np.asarray(faces)
    k = faces.argmin(axis=1)
    return np.stack([faces[np.arange(len(faces)), (k + i) % 3] for i in range(3)], axis=1)


def flip_some(faces, share=0.3, seed=0):
    pick = np.random.default_rng(seed).random(len(faces)) < share
    out = faces.copy()
    out[pick] = out[pick][:, ::-1]
    return out, pick


def suzanne():
    """Blender's monkey primitive, triangulated: consistently wound, open (eyes apart)."""
    bm = bmesh.new()
    bmesh.ops.create_monkey(bm)
    bmesh.ops.triangulate(bm, faces=bm.faces[:])
    v = np.array([x.co[:] for x in bm.verts])
    f = np.array([[loop.vert.index for loop in face.loops] for face in bm.faces])
    bm.free()
    return clean_mesh(v, f)


def sweep(v, f, angles):
    for angle, dv, df in dissolve.dissolve_sweep(v.astype("float32"), f.astype("int32"), angles):
        dv, df = clean_mesh(dv, df, 0.0, 1e-12)
        yield angle, dv, df


# -- make_winding_consistent ------------------------------------------------------------------


def test_reorientation_undoes_30_percent_flips_and_leaves_consistent_meshes_alone():
    v, f, _ = load_clean_mesh(PYMESHLAB_MESHES / "cow.obj")
    assert trimesh.Trimesh(v, f, process=False).is_winding_consistent
    same, n = make_winding_consistent(v, f)
    assert n == 0 and np.array_equal(same, f)
    bad, pick = flip_some(f)
    assert not trimesh.Trimesh(v, bad, process=False).is_winding_consistent
    fixed, n = make_winding_consistent(v, bad)
    assert n == pick.sum()
    # the same triangles, every one wound as in the original (a rotation of the same cycle)
    assert np.array_equal(canonical_cycles(fixed), canonical_cycles(f))
    assert trimesh.Trimesh(v, fixed, process=False).is_winding_consistent


def test_reorientation_keeps_each_patch_majority_and_separate_patches():
    box = trimesh.creation.box((1, 1, 1)).subdivide()
    inward = trimesh.creation.box((0.5, 0.5, 0.5))
    inward.apply_translation((2, 0, 0))
    v = np.r_[box.vertices, inward.vertices]
    f = np.r_[box.faces, inward.faces[:, ::-1] + len(box.vertices)]  # a whole patch inside-out
    bad = f.copy()
    bad[:5] = bad[:5, ::-1]  # a minority of the first patch
    fixed, n = make_winding_consistent(v, bad)
    assert n == 5
    # the first patch back to outward, the inside-out patch untouched (it is consistent)
    assert np.array_equal(canonical_cycles(fixed), canonical_cycles(f))
    tri = v[fixed]
    signed = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    assert signed[: len(box.faces)].sum() > 0 > signed[len(box.faces):].sum()


def test_reorientation_leaves_a_moebius_strip_alone():
    k = 12
    t = np.linspace(0, 2 * np.pi, k, endpoint=False)
    ring = lambda s: np.c_[(1 + s * np.cos(t / 2)) * np.cos(t), (1 + s * np.cos(t / 2)) * np.sin(t),  # noqa: E731
                          s * np.sin(t / 2)]
    v = np.r_[ring(-0.2), ring(0.2)]
    i = np.arange(k)
    j = (i + 1) % k
    # the last quad joins the strip with a half twist: inner meets outer
    j2 = np.where(i == k - 1, 0, j)
    a, b, c, d = i, np.where(i == k - 1, k + 0, j), np.where(i == k - 1, 0, k + j2), k + i
    f = np.r_[np.c_[a, b, c], np.c_[a, c, d]]
    fixed, n = make_winding_consistent(v, f)
    assert n == 0 and np.array_equal(fixed, f)


# -- SourceSurface: Blender's output gets the source's orientation back ----------------------


@pytest.mark.parametrize("name", ["airplane.obj", "cow.obj", "suzanne"])
def test_blender_flips_faces_and_orient_restores_them(name):
    """On these real, consistently wound meshes Blender's dissolve + triangulate folds faces
    over at large angles (measured: airplane 89 % of the area agreeing at 60°, cow 97.5 %,
    Suzanne 95 %); after the orientation pass every variant agrees on >= 99 %."""
    if name == "suzanne":
        v, f = suzanne()
    else:
        v, f, _ = load_clean_mesh(PYMESHLAB_MESHES / name)
    surface = dissolve.SourceSurface(v, f)
    before, after = [], []
    for _, dv, df in sweep(v, f, [45.0, 60.0]):
        oriented, n = surface.orient(dv, df)
        before.append(agreement(v, f, dv, df))
        after.append(agreement(v, f, dv, oriented))
        assert np.array_equal(np.sort(oriented, 1), np.sort(df, 1))  # same triangles
        assert n == (canonical_cycles(oriented) != canonical_cycles(df)).any(1).sum()
    assert min(before) < 0.99
    assert min(after) >= 0.99


def test_orient_follows_the_near_side_of_a_thin_board():
    board = trimesh.creation.box((1.0, 0.6, 0.002)).subdivide().subdivide()
    v, f = board.vertices, board.faces
    surface = dissolve.SourceSurface(v, f)
    [(_, dv, df)] = sweep(v, f, [5.0])
    assert len(df) == 12  # six sides, two triangles each
    fixed, n = surface.orient(dv, df)
    assert n == 0 and np.array_equal(fixed, df)
    back, n = surface.orient(dv, df[:, ::-1])  # every face the wrong way: all reversed back
    assert n == len(df)
    assert agreement(v, f, dv, back) == 1.0


def test_orient_keeps_either_winding_on_a_double_sided_source():
    """Two coincident sheets of opposite winding (different triangulations, shared vertices):
    the source faces both ways there, so a face keeps the winding it has."""
    xs = np.linspace(-0.5, 0.5, 5)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    v = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    idx = np.arange(25).reshape(5, 5)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    up = np.r_[np.c_[a, b, c], np.c_[a, c, d]]
    down = np.r_[np.c_[a, d, b], np.c_[b, d, c]]  # the other diagonal, facing -z
    f = np.r_[up, down]
    surface = dissolve.SourceSurface(v, f)
    for faces in (up, down):
        same, n = surface.orient(v, faces)
        assert n == 0 and np.array_equal(same, faces)
    # one-sided source: the same query does reverse the wrong way round
    one_sided = dissolve.SourceSurface(v, up)
    _, n = one_sided.orient(v, down)
    assert n == len(down)


# -- the stage: every stored variant agrees with the source ----------------------------------


def _model(tmp_path, name, v, f):
    root = tmp_path / "src"
    root.mkdir(exist_ok=True)
    trimesh.Trimesh(v, f, process=False).export(root / f"{name}.obj")
    [entry] = [e for e in discover(root) if e.id == name]
    return root, entry


def test_stored_variants_of_suzanne_take_the_source_winding(tmp_path, monkeypatch):
    """With a looser delta, Suzanne's stored variants include Blender's folded faces (measured:
    97.6 % at 42°); the stage stores them wound like the source."""
    v, f = suzanne()
    root, entry = _model(tmp_path, "suzanne", v, f)
    config = DecimateConfig(angles=(10.0, 30.0, 42.0), delta=0.06, up_axis="z")
    sv, sf, _ = load_clean_mesh(root / entry.path, up_axis="z")
    result = process_model(entry, root, config)
    assert result.kept and result.variants[0].angle == 42.0 and len(result.variants) > 1
    assert min(agreement(sv, sf, x.vertices, x.faces) for x in result.variants) >= 0.99
    # the same run without the orientation pass stores a flipped variant: the test can fail
    monkeypatch.setattr(process, "orient_variants", lambda v, f, chosen: (chosen, 0))
    raw = process_model(entry, root, config)
    assert min(agreement(sv, sf, x.vertices, x.faces) for x in raw.variants) < 0.99


def test_source_with_30_percent_flipped_faces_decimates_like_the_consistent_one(
    sample_tree, tmp_path
):
    entry = next(e for e in discover(sample_tree) if e.id.startswith("03001627/"))
    v, f, _ = load_clean_mesh(sample_tree / entry.path)  # canonical frame
    bad, _ = flip_some(f)
    root, flipped = _model(tmp_path, "chair", v, bad)
    config = DecimateConfig(angles=(1.0, 5.0, 20.0, 40.0), up_axis="z")
    good = process_model(_model(tmp_path, "chair_ok", v, f)[1], root, config)
    result = process_model(flipped, root, config)
    assert good.kept and result.kept
    # decimated as well as the consistent source: reorientation restores each face's winding,
    # not always its starting corner, and Blender's dissolve depends on corner order, so the
    # counts may differ a little (either way); the selection is no larger than 1.25x
    assert len(result.variants[0].faces) <= 1.25 * len(good.variants[0].faces)
    for x in result.variants:
        assert agreement(v, f, x.vertices, x.faces) >= 0.99
    # delimit NORMAL on the source as given barely decimates it
    as_given = DecimateConfig(
        angles=config.angles, up_axis="z", delimit=("NORMAL",), reorient_source=False
    )
    stuck = process_model(flipped, root, as_given)
    assert not stuck.kept and stuck.reason == "too_many_faces"
    assert len(result.variants[0].faces) * 4 < len(f)


# -- the setting: CLI, provenance, resume ---------------------------------------------------


def test_cli_delimit_is_recorded_and_resume_refuses_another(decimated, sample_tree, tmp_path):
    """The fixture was written with the defaults (delimit empty; conftest's 12-angle sweep); resuming it with
    ``--delimit normal`` is refused like any other changed setting, ``--delimit none`` resumes."""
    import shutil

    copy = tmp_path / "ds"
    shutil.copytree(decimated, copy)
    base = ["decimate", str(sample_tree), "--out", str(copy), "--shard-size", "3",
            "--timeout", "120", "--angles", ",".join(f"{a:g}" for a in SMALL_SWEEP), "--workers", "1", "--no-progress"]
    r = CliRunner().invoke(app, [*base, "--delimit", "normal"])
    assert r.exit_code == 2 and "delimit differ" in " ".join(r.output.split())
    r = CliRunner().invoke(app, [*base, "--delimit", "upside-down"])
    assert r.exit_code == 2 and "'upside-down' is not a delimit flag" in " ".join(r.output.split())
    r = CliRunner().invoke(app, [*base, "--delimit", "none", "--json"])
    assert r.exit_code == 0, r.output
    assert '"processed": 0' in r.stdout
    index = DecimatedDataset(copy).index
    assert index["config"]["delimit"] == [] and index["config"]["reorient_source"] is True
    assert "orientation" in index["provenance"]
