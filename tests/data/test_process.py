"""The per-model selection: Blender sweep, Hausdorff measurement, selection rule, invariants."""

import numpy as np
import pytest
import trimesh
from trimesh.proximity import closest_point

from conftest import PYMESHLAB_MESHES, REAL_MESHES
from meshgpt_data.blender import dissolve
from meshgpt_data.decimate.config import DecimateConfig
from meshgpt_data.decimate.discovery import discover
from meshgpt_data.decimate.process import decimation_variants, process_model, select_variants
from meshgpt_data.formats.decimated import DecimatedDataset
from meshgpt_data.mesh.hausdorff import HausdorffMeter, surface_samples
from meshgpt_data.mesh.reading import load_clean_mesh

CONFIG = DecimateConfig()


def grid_plane(n: int):
    """A flat n x n grid of 2 n^2 coplanar triangles, counter-clockwise seen from +z."""
    m = trimesh.creation.box((1, 1, 1e-3)).subdivide().subdivide()
    xs = np.linspace(-0.5, 0.5, n + 1)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    v = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.r_[np.c_[a, b, c], np.c_[a, c, d]]
    del m
    return v, f


def independent_hausdorff(va, fa, vb, fb, n=3000, seed=7):
    """Symmetric Hausdorff by trimesh's exact closest-point queries (no pymeshlab involved)."""
    def one_way(v1, f1, v2, f2):
        m1 = trimesh.Trimesh(v1, f1, process=False)
        m2 = trimesh.Trimesh(v2, f2, process=False)
        pts = np.r_[v1, trimesh.sample.sample_surface(m1, n, seed=seed)[0]]
        return float(closest_point(m2, pts)[1].max())

    return max(one_way(va, fa, vb, fb), one_way(vb, fb, va, fa))


def test_sweep_dissolves_a_flat_grid_to_two_triangles():
    v, f = grid_plane(8)
    [(angle, dv, df)] = list(dissolve.dissolve_sweep(v, f, [1.0]))
    assert angle == 1.0 and df.shape == (2, 3)
    # every surviving vertex is an original one, not moved
    assert all(np.isclose(v, p, atol=1e-6).all(1).any() for p in dv)
    # winding kept: normals still point to +z
    t = dv[df]
    assert (np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])[:, 2] > 0).all()


def test_sweep_yields_every_angle_in_order_and_keeps_curvature_at_small_angles():
    cyl = trimesh.creation.cylinder(radius=0.3, height=1.0, sections=32)  # 11.25 deg between sides
    out = list(dissolve.dissolve_sweep(cyl.vertices, cyl.faces, [1.0, 5.0, 20.0]))
    assert [a for a, _, _ in out] == [1.0, 5.0, 20.0]
    faces = [len(f) for _, _, f in out]
    assert faces[0] == faces[1] == 2 * 32 + 2 * 30  # caps dissolve, the 11.25 deg sides cannot
    assert faces[2] < faces[1]  # at 20 deg the sides merge too


def test_decimation_variants_are_distinct_and_start_with_original():
    v, f = grid_plane(4)
    variants = decimation_variants(v, f, CONFIG)
    assert variants[0][0] == 0.0 and len(variants[0][2]) == len(f)
    assert len(variants) == 2  # every angle gives the same two triangles: one variant
    assert variants[1][0] == 1.0 and len(variants[1][2]) == 2


def test_select_rule():
    tri = lambda n: np.zeros((n, 3), int)  # noqa: E731
    measured = [
        (0.0, 0.0, None, tri(900)),
        (1.0, 0.002, None, tri(500)),
        (5.0, 0.007, None, tri(300)),
        (6.0, 0.007, None, tri(250)),  # tie on distance: fewer faces wins
        (9.0, 0.0099, None, tri(1000)),  # largest below delta, but over the face limit
        (20.0, 0.05, None, tri(10)),  # above delta
    ]
    selected, aug = select_variants(measured, delta=0.01, max_faces=800)
    assert selected[0] == 9.0  # the rule picks by distance; the face filter comes after
    assert [m[0] for m in aug] == [1.0, 5.0, 6.0]
    selected, aug = select_variants(measured[:4], delta=0.01, max_faces=800)
    assert selected[0] == 6.0 and [m[0] for m in aug] == [1.0, 5.0]
    selected, _ = select_variants(measured[:1] + measured[-1:], delta=0.01, max_faces=800)
    assert selected[0] == 0.0  # the original is the fallback


def test_surface_samples_deterministic_and_on_surface():
    m = trimesh.creation.icosphere(2)
    a = surface_samples(m.vertices, m.faces, 500, seed=3)
    b = surface_samples(m.vertices, m.faces, 500, seed=3)
    assert a.shape == (500, 3) and np.array_equal(a, b)
    assert not np.array_equal(a, surface_samples(m.vertices, m.faces, 500, seed=4))
    assert closest_point(m, a)[1].max() < 1e-9


def test_hausdorff_known_distances():
    v, f = grid_plane(6)
    meter = HausdorffMeter(v, f, samples=2000, seed=0)
    assert meter.distance(v, f) == pytest.approx(0.0, abs=1e-9)
    assert meter.distance(v + [0, 0, 0.03], f) == pytest.approx(0.03, rel=1e-6)
    # a smaller square: the original's far corner is 0.2*sqrt(2) away
    assert meter.distance(v * 0.6, f) == pytest.approx(0.2 * np.sqrt(2), rel=1e-3)
    # early stop: the vertex lower bound is returned once it passes stop_at
    assert meter.distance(v + [0, 0, 0.5], f, stop_at=0.01) == pytest.approx(0.5, rel=1e-6)


def test_hausdorff_is_reproducible_across_meters():
    m = trimesh.creation.icosphere(3)
    c = trimesh.creation.icosphere(1)
    d1 = HausdorffMeter(m.vertices, m.faces, 4000, 0).distance(c.vertices, c.faces)
    _ = HausdorffMeter(m.vertices, m.faces, 4000, 0).distance(m.vertices * 0.9, m.faces)
    d2 = HausdorffMeter(m.vertices, m.faces, 4000, 0).distance(c.vertices, c.faces)
    assert d1 == d2 and d1 > 0.01


def check_model_invariants(original_v, original_f, variants, config, measured=4):
    """The invariants every stored model must satisfy. The independent (trimesh) distance and
    winding checks, seconds per variant, run on ``measured`` of them: the selected one and
    others spread evenly over the list, its last among them."""
    selected = variants[0]
    assert len(selected.faces) <= config.max_faces
    for v in variants:
        assert v.vertices.dtype == np.float32 and v.faces.dtype == np.int32
        assert len(v.faces) <= config.max_faces
        assert 0 <= v.hausdorff < config.delta
        assert (np.abs(v.vertices) <= 0.5 + 1e-6).all()  # inside the canonical unit box
    picked = sorted({round(i) for i in np.linspace(0, len(variants) - 1, min(measured, len(variants)))})
    for v in [variants[i] for i in picked]:
        # distance re-measured independently agrees and stays below delta
        d = independent_hausdorff(original_v, original_f, v.vertices.astype(float), v.faces)
        assert d < config.delta
        assert d == pytest.approx(v.hausdorff, abs=1.5e-3)
        # winding unchanged: each variant face faces the same way as the original surface there
        m = trimesh.Trimesh(original_v, original_f, process=False)
        t = v.vertices[v.faces].astype(float)
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        big = np.linalg.norm(n, axis=1) > 1e-6
        _, _, tri = closest_point(m, t.mean(1)[big])
        assert ((n[big] * m.face_normals[tri]).sum(1) > 0).mean() > 0.98
    # the selected variant spans the canonical box (within the Hausdorff error)
    ext = selected.vertices.max(0) - selected.vertices.min(0)
    assert ext.max() == pytest.approx(1.0, abs=2 * config.delta)


@pytest.mark.slow
@pytest.mark.parametrize("name", REAL_MESHES)
def test_real_meshes_invariants(name):
    """pymeshlab's shipped meshes (cube, bone, cow): the whole selection, then the invariants.

    Bone and cow are organic and stay above 800 faces within delta, so they are rejected with
    the paper's limit; with the limit lifted they are kept and every invariant is checked.
    """
    root = PYMESHLAB_MESHES
    [entry] = [e for e in discover(root) if e.path == name]
    v, f, _ = load_clean_mesh(root / name, up_axis="y")
    paper = process_model(entry, root, CONFIG)
    assert paper.kept == (name == "cube.obj")
    if not paper.kept:
        assert paper.reason == "too_many_faces" and "800" in paper.detail
    lifted = DecimateConfig(max_faces=100_000)
    result = process_model(entry, root, lifted)
    assert result.kept
    check_model_invariants(v, f, result.variants, lifted)
    assert result.source_faces >= len(result.variants[0].faces)
    if name != "cube.obj":
        assert len(result.variants[0].faces) < len(f)  # planar decimation removed faces


@pytest.mark.slow
def test_sample_tree_invariants(decimated, sample_tree, small_config):
    ds = DecimatedDataset(decimated)
    assert len(ds) >= 4
    for model in ds:
        v, f, _ = load_clean_mesh(sample_tree / model.source, up_axis="y")
        assert model.selected.faces.shape[0] < len(f)  # planar decimation did real work
        check_model_invariants(v, f, model.variants, small_config)


def measure_everything(root, entry, config):
    """The selection without any shortcut: every distinct variant measured in full."""
    v, f, _ = load_clean_mesh(root / entry.path, up_axis=config.up_axis)
    variants = decimation_variants(v, f, config)
    meter = HausdorffMeter(v, f, config.hausdorff_samples, config.hausdorff_seed)
    measured = [(0.0, 0.0, *variants[0][1:])]
    measured += [(a, meter.distance(dv, df), dv, df) for a, dv, df in variants[1:]]
    return select_variants(measured, config.delta, config.max_faces)


@pytest.mark.slow
@pytest.mark.parametrize("which", ["cow.obj", "bone.ply", "lamps"])
def test_shortcuts_do_not_change_the_outcome(which, sample_tree):
    """The lower-bound stop and the early too_many_faces rejection give what full measurement gives."""
    if which == "lamps":
        root = sample_tree
        entries = [e for e in discover(root) if e.category == "lamp"]
    else:
        root = PYMESHLAB_MESHES
        entries = [e for e in discover(root) if e.path == which]
    for entry in entries:
        result = process_model(entry, root, CONFIG)
        selected, augmentation = measure_everything(root, entry, CONFIG)
        if len(selected[3]) > CONFIG.max_faces:
            assert result.reason == "too_many_faces"
        else:
            assert result.kept
            got = [(v.angle, v.hausdorff, len(v.faces)) for v in result.variants]
            assert got == [(m[0], m[1], len(m[3])) for m in [selected, *augmentation]]
