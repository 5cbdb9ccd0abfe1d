"""Each kind of bad input gets a recorded rejection with a specific reason, or is kept if valid."""

from pathlib import Path

import numpy as np
import pytest

from meshgpt_data.decimate.config import DecimateConfig
from meshgpt_data.decimate.discovery import discover
from meshgpt_data.decimate.process import process_model
from meshgpt_data.mesh.reading import read_mesh

SYNSET = "03001627"
CUBE_QUADS = """# a cube of quads
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0 0 1
v 1 0 1
v 1 1 1
v 0 1 1
f 1 4 3 2
f 5 6 7 8
f 1 2 6 5
f 2 3 7 6
f 3 4 8 7
f 4 1 5 8
"""


def shapenet_model(tmp_path: Path, content: bytes | None, name: str = "m") -> Path:
    """A one-model ShapeNet tree whose OBJ holds ``content`` (None: leave it out)."""
    root = tmp_path / "src"
    models = root / SYNSET / name / "models"
    models.mkdir(parents=True)
    (root / "taxonomy.json").write_text('[{"synsetId": "03001627", "name": "chair,seat", "children": []}]')
    if content is not None:
        (models / "model_normalized.obj").write_bytes(content)
    return root


def run_one(root: Path):
    [entry] = discover(root)
    return process_model(entry, root, DecimateConfig())


def test_empty_file(tmp_path):
    r = run_one(shapenet_model(tmp_path, b""))
    assert (r.reason, r.detail) == ("empty", "the file is empty")


def test_binary_garbage(tmp_path):
    garbage = np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes()
    r = run_one(shapenet_model(tmp_path, garbage))
    assert r.reason == "unreadable" and "binary" in r.detail


def test_text_garbage_has_no_faces(tmp_path):
    r = run_one(shapenet_model(tmp_path, b"this is not a mesh\n" * 20))
    assert r.reason == "empty"


def test_truncated_obj_keeps_what_is_complete(tmp_path):
    full = CUBE_QUADS.encode()
    cut = full[: full.index(b"f 3 4 8 7") + 5]  # stops in the middle of a face line
    r = run_one(shapenet_model(tmp_path, cut))
    assert r.kept
    assert r.source_faces == 8  # four complete quads, triangulated; the torn line is dropped


def test_truncated_obj_before_any_face(tmp_path):
    r = run_one(shapenet_model(tmp_path, CUBE_QUADS.encode()[:30]))  # ends inside "v 1 "
    assert r.reason == "unreadable"


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_non_finite_coordinates(tmp_path, bad):
    text = CUBE_QUADS.replace("v 1 1 1", f"v 1 {bad} 1").encode()
    r = run_one(shapenet_model(tmp_path, text))
    assert r.reason == "invalid_geometry" and "NaN or Inf" in r.detail


def test_face_index_out_of_range(tmp_path):
    r = run_one(shapenet_model(tmp_path, (CUBE_QUADS + "f 1 2 99\n").encode()))
    assert r.reason == "invalid_geometry" and "out of range" in r.detail


def test_no_faces(tmp_path):
    r = run_one(shapenet_model(tmp_path, b"v 0 0 0\nv 1 0 0\nv 0 1 0\n"))
    assert r.reason == "empty"


def test_all_faces_degenerate(tmp_path):
    text = b"v 0 0 0\nv 1 0 0\nv 2 0 0\nv 0 1 0\nf 1 2 3\nf 1 1 4\nf 4 4 4\n"
    r = run_one(shapenet_model(tmp_path, text))
    assert r.reason == "invalid_geometry" and "degenerate" in r.detail


def test_directory_instead_of_obj(tmp_path):
    root = shapenet_model(tmp_path, None)
    (root / SYNSET / "m" / "models" / "model_normalized.obj").mkdir()
    r = run_one(root)
    assert r.reason == "missing" and "is a directory" in r.detail


def test_model_folder_without_models(tmp_path):
    root = tmp_path / "src"
    (root / SYNSET / "m").mkdir(parents=True)
    r = run_one(root)
    assert r.reason == "missing" and "models/" in r.detail


def test_missing_obj(tmp_path):
    r = run_one(shapenet_model(tmp_path, None))
    assert r.reason == "missing" and "not found" in r.detail


def test_non_utf8_comment_is_a_valid_mesh(tmp_path):
    text = b"# exported by caf\xe9 \xff\xfe tools\n" + CUBE_QUADS.encode()
    r = run_one(shapenet_model(tmp_path, text))
    assert r.kept and r.source_faces == 12


def test_quads_are_triangulated_and_winding_kept(tmp_path):
    r = run_one(shapenet_model(tmp_path, CUBE_QUADS.encode()))
    assert r.kept and r.source_faces == 12
    sel = r.variants[0]
    assert sel.faces.shape == (12, 3) and sel.hausdorff == 0.0
    # outward winding: the signed volume of the closed cube stays positive
    t = sel.vertices[sel.faces].astype(float)
    assert np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6 > 0


def test_ngon_faces(tmp_path):
    # a hexagonal prism whose caps are single 6-gons
    ang = np.arange(6) * np.pi / 3
    ring = np.c_[np.cos(ang), np.sin(ang)]
    lines = [f"v {x:.6f} 0 {z:.6f}" for x, z in ring] + [f"v {x:.6f} 1 {z:.6f}" for x, z in ring]
    lines += ["f 6 5 4 3 2 1", "f 7 8 9 10 11 12"]
    lines += [f"f {i + 1} {(i + 1) % 6 + 1} {(i + 1) % 6 + 7} {i + 7}" for i in range(6)]
    r = run_one(shapenet_model(tmp_path, ("\n".join(lines) + "\n").encode()))
    assert r.kept
    assert r.source_faces == 2 * 4 + 6 * 2  # each hexagon fans into 4 triangles, quads into 2
    assert len(r.variants[0].faces) == 20


def test_materials_are_never_loaded(tmp_path):
    text = b"mtllib model_normalized.mtl\nusemtl wood\nvt 0 0\nvt 1 0\nvt 0 1\n" + CUBE_QUADS.encode()
    root = shapenet_model(tmp_path, text)
    (root / SYNSET / "m" / "models" / "model_normalized.mtl").write_text("newmtl wood\nmap_Kd missing.png\n")
    v, f = read_mesh(root / SYNSET / "m" / "models" / "model_normalized.obj")
    assert f.shape == (12, 3)


def test_relative_indices_after_a_group(tmp_path):
    """3ds Max writes faces relative to the end (f -3 -2 -1) after a 'g' line; that is valid OBJ."""
    lines = CUBE_QUADS.splitlines()
    verts = [line for line in lines if line.startswith("v ")]
    faces = [line for line in lines if line.startswith("f ")]
    relative = [
        "f " + " ".join(str(int(i) - 9) for i in face.split()[1:]) for face in faces
    ]  # vertex k of 8 is -(9 - k)
    text = "\n".join(["mtllib x.mtl", "g", *verts, "g objdefault", "usemtl m", *relative]) + "\n"
    r = run_one(shapenet_model(tmp_path, text.encode()))
    assert r.kept and r.source_faces == 12


@pytest.mark.parametrize("suffix", [".ply", ".off", ".stl", ".glb"])
def test_plain_folder_formats(tmp_path, suffix):
    import trimesh

    box = trimesh.creation.box((1.0, 2.0, 3.0))
    box.export(tmp_path / f"box{suffix}")
    v, f = read_mesh(tmp_path / f"box{suffix}")
    assert f.shape == (12, 3)
    assert np.allclose(np.ptp(v, axis=0), [1.0, 2.0, 3.0])
    [entry] = discover(tmp_path)
    assert entry.id == "box" and entry.category == ""
    r = process_model(entry, tmp_path, DecimateConfig(up_axis="z"))
    assert r.kept and len(r.variants[0].faces) == 12
