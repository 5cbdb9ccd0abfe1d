"""Eight-view metallic renders (meshgpt_data.blender.fid_views): cameras, shading, normalisation,
determinism, the folder layout with resume and recorded failures, the mesh sources."""

import bpy  # noqa: I001  (must precede any pymeshlab import in this process)
import ctypes
import hashlib
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from meshgpt_data.blender import fid_views as views
from meshgpt_data.blender.fid_views import (
    CAMERA_FOV,
    FAILURES_NAME,
    FRAME_MARGIN,
    MANIFEST_NAME,
    VIEW_AZIMUTHS,
    VIEW_COUNT,
    ViewRenderer,
    camera_location,
    mesh_items_from_dataset,
    mesh_items_from_folder,
    normalise_mesh,
    render_folder,
    render_views,
    view_cameras,
)
from meshgpt_data.mesh.geometry import GeometryError

SIZE = 64  # small images and few samples: the whole file runs in well under a minute
SAMPLES = 4


def _asymmetric() -> tuple[np.ndarray, np.ndarray]:
    """A 1 x 0.7 x 0.5 box with a small cube on its top at the back-left (-x, +y) corner: no
    rotation about z maps it onto itself, so the eight views all differ."""
    body = trimesh.creation.box((1.0, 0.7, 0.5))
    bump = trimesh.creation.box((0.2, 0.2, 0.2))
    bump.apply_translation((-0.35, 0.2, 0.35))
    mesh = trimesh.util.concatenate([body, bump])
    # float32-exact coordinates: a binary PLY (float32) stores them without rounding
    vertices = np.asarray(mesh.vertices, dtype=np.float32).astype(np.float64)
    return vertices, np.asarray(mesh.faces, dtype=np.int64)


def _tetrahedron() -> tuple[np.ndarray, np.ndarray]:
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int64)
    return vertices, faces


ASYM = _asymmetric()
TETRA = _tetrahedron()


def _data_counts() -> dict:
    kinds = ["objects", "meshes", "materials", "scenes", "cameras", "lights", "worlds", "images"]
    return {k: len(getattr(bpy.data, k)) for k in kinds}


def _mesh_mask(image: np.ndarray) -> np.ndarray:
    """Pixels that are not the white background, ``(H, W) bool``."""
    return (255 - image.astype(np.int16)).max(axis=2) > 10


def _project(point: np.ndarray, azimuth: float, size: int) -> tuple[int, int]:
    """Pixel ``(row, col)`` of a world point in the view at ``azimuth`` (pinhole camera)."""
    eye = camera_location(azimuth)
    forward = -eye / np.linalg.norm(eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = point - eye
    t = math.tan(math.radians(CAMERA_FOV) / 2)
    x, y = rel @ right / (rel @ forward) / t, rel @ up / (rel @ forward) / t
    return int((1 - y) / 2 * size), int((x + 1) / 2 * size)


@pytest.fixture(scope="module")
def asym_views() -> list[np.ndarray]:
    return render_views(*ASYM, size=96, samples=8)


def test_cameras_frame_the_unit_box():
    assert VIEW_COUNT == 8 and len(view_cameras()) == 8
    assert [az for az, _ in view_cameras()] == [45.0 * i for i in range(8)]
    assert len({el for _, el in view_cameras()}) == 1
    # every corner of [-0.5, 0.5]^3 projects inside the frame, with the documented margin
    corners = np.array(np.meshgrid(*[[-0.5, 0.5]] * 3)).reshape(3, -1).T
    t = math.tan(math.radians(CAMERA_FOV) / 2)
    for azimuth in VIEW_AZIMUTHS:
        eye = camera_location(azimuth)
        forward = -eye / np.linalg.norm(eye)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        rel = corners - eye
        depth = rel @ forward
        assert np.abs(rel @ right / depth).max() <= t / FRAME_MARGIN
        assert np.abs(rel @ up / depth).max() <= t / FRAME_MARGIN


def test_eight_distinct_shaded_views(asym_views):
    assert len(asym_views) == VIEW_COUNT
    for image in asym_views:
        assert image.shape == (96, 96, 3) and image.dtype == np.uint8
        mask = _mesh_mask(image)
        assert 0.05 < mask.mean() < 0.9  # the mesh covers part of the image
        # a pure white background, which the mesh never reaches at the border (the margin)
        for border in (image[0], image[-1], image[:, 0], image[:, -1]):
            assert (border == 255).all()
        shades = image[mask][:, 0].astype(int)
        assert np.ptp(shades) > 60 and len(np.unique(shades)) > 20
        assert (image[..., 0] == image[..., 1]).all() and (image[..., 1] == image[..., 2]).all()
    for i in range(VIEW_COUNT):  # the camera moves: no two views alike
        for j in range(i):
            assert np.abs(asym_views[i].astype(int) - asym_views[j]).mean() > 2, (i, j)


def test_faces_of_different_orientation_differ(asym_views):
    """At azimuth 45 the box shows its top, its -y face (image left) and its +x face (image
    right); a metal under a direction-dependent world gives each a clearly different shade."""
    vertices, _ = normalise_mesh(*ASYM)
    body = vertices[:8]  # the box's own corners come first
    lo, hi = body.min(axis=0), body.max(axis=0)
    centre = (lo + hi) / 2
    points = {
        "top": np.array([centre[0], centre[1], hi[2]]),
        "front": np.array([centre[0], lo[1], centre[2]]),
        "right": np.array([hi[0], centre[1], centre[2]]),
    }
    image = asym_views[1].astype(float)
    assert VIEW_AZIMUTHS[1] == 45.0
    shade = {}
    for name, point in points.items():
        r, c = _project(point, 45.0, 96)
        patch = image[r - 2 : r + 3, c - 2 : c + 3, 0]
        assert patch.max() < 245, name  # on the mesh, not the background
        shade[name] = patch.mean()
    values = sorted(shade.values())
    assert min(np.diff(values)) > 12, shade


def test_deterministic_scene_reuse_and_normalisation(asym_views):
    before = _data_counts()
    vertices, faces = ASYM
    with ViewRenderer(96, "cycles", 8) as renderer:
        renderer.render(*TETRA)  # an earlier mesh in the same scene changes nothing
        again = renderer.render(vertices, faces)
        # scaled x3 and shifted: normalisation brings it back to the same frame
        moved = renderer.render(vertices * 3.0 + np.array([0.3, -1.7, 2.1]), faces)
        # unreferenced vertices (even NaN, even far away) do not take part in the bounding box
        extra = np.vstack([vertices, [[np.nan, 0.0, 0.0], [50.0, 50.0, 50.0]]])
        padded = renderer.render(extra, faces)
    for a, b, c, d in zip(asym_views, again, moved, padded):
        assert a.tobytes() == b.tobytes() == c.tobytes() == d.tobytes()
    assert _data_counts() == before  # the scene and everything in it are removed


_FRESH = """
import bpy, hashlib, sys
import numpy as np
from meshgpt_data.blender.fid_views import render_views
data = np.load(sys.argv[1])
images = render_views(data["v"], data["f"], size=64, samples=4)
sys.stdout.write(hashlib.sha256(np.stack(images).tobytes()).hexdigest())
"""


def test_same_pixels_in_a_fresh_process(tmp_path):
    np.savez(tmp_path / "mesh.npz", v=ASYM[0], f=ASYM[1])
    here = hashlib.sha256(np.stack(render_views(*ASYM, size=SIZE, samples=SAMPLES)).tobytes())
    done = subprocess.run(
        [sys.executable, "-c", _FRESH, str(tmp_path / "mesh.npz")],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    assert done.stdout == here.hexdigest()


@pytest.mark.parametrize(
    "vertices, faces, reason",
    [
        (TETRA[0], np.zeros((0, 3), np.int64), "empty"),
        (np.where(np.arange(4)[:, None] == 1, np.nan, TETRA[0]), TETRA[1], "invalid_geometry"),
        (TETRA[0], TETRA[1] + 1, "invalid_geometry"),  # index 4 of 4 vertices
        (np.zeros((4, 3)), TETRA[1], "invalid_geometry"),  # zero extent
    ],
)
def test_bad_meshes_raise(vertices, faces, reason):
    with pytest.raises(GeometryError) as caught:
        normalise_mesh(vertices, faces)
    assert caught.value.reason == reason


def _write_y_up(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Store a z-up mesh as a y-up file: reading rotates ``[:, [2, 0, 1]]`` back."""
    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(vertices[:, [1, 2, 0]], faces, process=False).export(path)


def test_folder_items_rotate_y_up(tmp_path):
    _write_y_up(tmp_path / "b" / "asym.ply", *ASYM)
    _write_y_up(tmp_path / "a" / "tetra.OBJ", *TETRA)
    (tmp_path / "a" / "notes.txt").write_text("not a mesh")
    items = mesh_items_from_folder(tmp_path, up_axis="y")
    assert [name for name, _ in items] == ["a/tetra", "b/asym"]
    vertices, faces = items[1][1]()
    np.testing.assert_array_equal(vertices, ASYM[0])  # binary PLY: exact coordinates
    np.testing.assert_array_equal(faces, ASYM[1])
    z_up = dict(mesh_items_from_folder(tmp_path))
    np.testing.assert_array_equal(z_up["b/asym"]()[0], ASYM[0][:, [1, 2, 0]])
    with pytest.raises(ValueError):
        mesh_items_from_folder(tmp_path, up_axis="w")


def test_render_folder_layout_resume_and_failures(tmp_path, capfd):
    source = tmp_path / "in"
    _write_y_up(source / "chair" / "asym.ply", *ASYM)
    (source / "chair" / "empty.obj").write_text("")
    nan_vertices = TETRA[0].copy()
    nan_vertices[2, 1] = np.nan
    items = mesh_items_from_folder(source, up_axis="y") + [
        ("table/tetra", *TETRA),
        ("bad/nan", nan_vertices, TETRA[1]),
        ("bad/range", TETRA[0], TETRA[1] * 2),
        ("bad/none", TETRA[0], np.zeros((0, 3), np.int64)),
        ("../escape", *TETRA),
        ("table/tetra", *TETRA),  # repeated name
    ]
    out = tmp_path / "out"
    manifest = render_folder(items, out, size=SIZE, samples=SAMPLES, progress=True)

    assert manifest["counts"] == {"total": 8, "rendered": 2, "skipped": 0, "failed": 6}
    assert json.loads((out / MANIFEST_NAME).read_text()) == manifest
    settings = manifest["settings"]
    assert settings["engine"] == "cycles" and settings["size"] == SIZE
    assert settings["samples"] == SAMPLES and settings["blender_version"] == bpy.app.version_string
    assert len(settings["cameras"]["views"]) == VIEW_COUNT and settings["normalisation"]
    failures = [json.loads(line) for line in (out / FAILURES_NAME).read_text().splitlines()]
    reasons = {f["name"]: f["reason"] for f in failures}
    assert reasons == {
        "chair/empty": "empty",
        "bad/nan": "invalid_geometry",
        "bad/range": "invalid_geometry",
        "bad/none": "empty",
        "../escape": "bad_name",
        "table/tetra": "bad_name",
    }
    for name in ("chair/asym", "table/tetra"):
        for i in range(VIEW_COUNT):
            with Image.open(out / name / f"view_{i}.png") as image:
                assert image.mode == "RGB" and image.size == (SIZE, SIZE)
    assert not list(out.rglob("*.tmp")) and not (out / "bad").exists()
    # the y-up file rendered like the z-up arrays it came from
    direct = render_views(*ASYM, size=SIZE, samples=SAMPLES)
    assert np.array_equal(np.asarray(Image.open(out / "chair/asym/view_5.png")), direct[5])
    ctypes.CDLL(None).fflush(None)  # Blender prints from C: flush its buffers before looking
    captured = capfd.readouterr()
    assert captured.out == ""
    assert "render" in captured.err  # the progress bar went to stderr

    # a rerun skips finished meshes without touching their files
    names = ("chair/asym", "table/tetra")
    views_of = {n: [out / n / f"view_{i}.png" for i in range(VIEW_COUNT)] for n in names}
    stamps = {p: p.stat().st_mtime_ns for paths in views_of.values() for p in paths}
    stale = out / "bad" / "nan" / "view_0.png"  # as if left by an earlier run
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"old")
    counts = render_folder(items, out, size=SIZE, samples=SAMPLES, progress=False)["counts"]
    assert counts == {"total": 8, "rendered": 0, "skipped": 2, "failed": 6}
    assert all(p.stat().st_mtime_ns == t for p, t in stamps.items())
    assert not stale.exists()  # a failed mesh keeps no views

    # a mesh with a missing view is rendered again, to the same bytes
    old = views_of["table/tetra"][0].read_bytes()
    views_of["table/tetra"][3].unlink()
    counts = render_folder(items, out, size=SIZE, samples=SAMPLES, progress=False)["counts"]
    assert counts["rendered"] == 1 and counts["skipped"] == 1
    assert views_of["table/tetra"][3].exists() and views_of["table/tetra"][0].read_bytes() == old
    assert all(p.stat().st_mtime_ns == stamps[p] for p in views_of["chair/asym"])

    # other settings do not resume into this folder
    with pytest.raises(ValueError, match="other settings"):
        render_folder(items, out, size=SIZE + 8, samples=SAMPLES, progress=False)
    ctypes.CDLL(None).fflush(None)
    assert capfd.readouterr().out == ""


def test_dataset_items(monkeypatch):
    """Names are <category>/<id with '/' replaced>; vertices are dequantized bin centres."""
    from meshgpt_data.formats import tokenized

    class Mesh:
        def __init__(self, model_id, category, q):
            self.id, self.category = model_id, category
            self.vertices, self.faces = q, TETRA[1].astype(np.int32)

    q = np.array([[0, 0, 0], [127, 0, 0], [0, 127, 0], [0, 0, 127]], dtype=np.uint8)

    class FakeDataset:
        def __init__(self, path, split=None, category=None):
            assert (split, category) == ("test", "chair")
            self.levels = 128
            self.meshes = [Mesh("03001627/abc", "chair", q)]

        def __iter__(self):
            return iter(self.meshes)

    monkeypatch.setattr(tokenized, "TokenizedDataset", FakeDataset)
    items = mesh_items_from_dataset("unused", split="test", category="chair")
    assert [name for name, _ in items] == ["chair/03001627_abc"]
    vertices, faces = items[0][1]()
    assert vertices.dtype == np.float32 and vertices.min() == -0.5 + 0.5 / 128
    assert faces.shape == (4, 3)


def test_workbench_matcap():
    if not views.workbench_available():
        pytest.skip("no OpenGL (EGL) context for the workbench engine here")
    first = render_views(*ASYM, size=SIZE, engine="workbench")
    second = render_views(*ASYM, size=SIZE, engine="workbench")
    assert [a.tobytes() for a in first] == [b.tobytes() for b in second]
    for image in first:
        mask = _mesh_mask(image)
        assert 0.05 < mask.mean() < 0.9
        assert np.ptp(image[mask][:, 0].astype(int)) > 60
    assert np.abs(first[0].astype(int) - first[2]).mean() > 2


def test_no_stdout_from_render_views(capfd):
    render_views(*TETRA, size=32, samples=1)
    ctypes.CDLL(None).fflush(None)
    assert capfd.readouterr().out == ""


def test_cli_render_dataset_and_folder(tokenized, tmp_path):
    """`meshgpt-model render` on a tokenized dataset (a split) and on a folder with a bad file."""
    from typer.testing import CliRunner

    from meshgpt_data.formats.tokenized import TokenizedDataset
    from meshgpt_model.cli import app

    out = tmp_path / "ref"
    args = ["render", str(tokenized), "--out", str(out), "--split", "test", "--size", "32", "--samples", "2"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    test_meshes = list(TokenizedDataset(tokenized, split="test"))
    assert len(test_meshes) > 0
    for mesh in test_meshes:
        folder = out / mesh.category / mesh.id.replace("/", "_")
        assert sorted(p.name for p in folder.iterdir()) == [f"view_{i}.png" for i in range(VIEW_COUNT)]
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    assert manifest["counts"]["rendered"] == len(test_meshes) and manifest["complete"]
    r = CliRunner().invoke(app, args)  # resumes: nothing rendered again
    assert r.exit_code == 0 and json.loads((out / MANIFEST_NAME).read_text())["counts"]["skipped"] == len(test_meshes)

    src = tmp_path / "meshes"
    (src / "chair").mkdir(parents=True)
    trimesh.Trimesh(*TETRA).export(src / "chair" / "tetra.obj")
    (src / "broken.obj").write_text("")
    r = CliRunner().invoke(app, ["render", str(src), "--out", str(tmp_path / "gen"), "--size", "32", "--samples", "2"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "gen" / "chair" / "tetra" / "view_7.png").is_file()
    failures = [json.loads(line) for line in (tmp_path / "gen" / FAILURES_NAME).read_text().splitlines()]
    assert [f["name"] for f in failures] == ["broken"]
    r = CliRunner().invoke(app, ["render", str(src), "--out", str(tmp_path / "gen"), "--engine", "eevee"])
    assert r.exit_code == 2 and "--engine" in r.output


def test_zero_area_mesh_is_a_failure_not_white_images(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "line.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    manifest = render_folder(mesh_items_from_folder(src), tmp_path / "out", size=SIZE, samples=SAMPLES, progress=False)
    assert manifest["counts"]["failed"] == 1 and manifest["counts"]["rendered"] == 0
    failure = json.loads((tmp_path / "out" / FAILURES_NAME).read_text())
    assert "zero surface area" in failure["detail"]


def test_cli_render_empty_folder_one_clear_error(tmp_path):
    from typer.testing import CliRunner

    from meshgpt_model.cli import app

    (tmp_path / "empty").mkdir()
    r = CliRunner().invoke(app, ["render", str(tmp_path / "empty"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2
    assert r.output.count("error:") == 1 and "no meshes" in r.output
