"""Tests for the procedurally generated ShapeNetCore v2-style sample tree."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import trimesh

from meshgpt_data.toolkit.sample import SAMPLE_CATEGORIES, write_sample_tree

COUNT = 3
FILES = {"model_normalized.obj", "model_normalized.mtl", "model_normalized.json"}
CHAIR, TABLE, BENCH, LAMP = "03001627", "04379243", "02828884", "03636649"


@pytest.fixture(scope="module")
def tree(tmp_path_factory) -> tuple[Path, list[str]]:
    root = tmp_path_factory.mktemp("shapenet")
    return root, write_sample_tree(root, count=COUNT, seed=0)


def _obj(root: Path, model: str) -> Path:
    return root / model / "models" / "model_normalized.obj"


def _snapshot(root: Path) -> dict[str, bytes]:
    files = sorted(p for p in root.rglob("*") if p.is_file())
    return {str(p.relative_to(root)): p.read_bytes() for p in files}


def _load(path: Path) -> trimesh.Trimesh:
    return trimesh.load(path, force="mesh", process=False, skip_materials=True)


def _parts(path: Path) -> dict[str, trimesh.Trimesh]:
    """Each ``o`` block welded on exact positions (seams split in the file are joined)."""
    scene = trimesh.load(
        path, process=False, skip_materials=True, split_objects=True, group_material=False
    )
    return {n: trimesh.Trimesh(g.vertices, g.faces) for n, g in scene.geometry.items()}


def _v_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("v ")]


def test_layout_matches_shapenet_v2(tree):
    root, models = tree
    assert models == sorted(models)
    assert len(models) == len(set(models)) == COUNT * len(SAMPLE_CATEGORIES)

    taxonomy = json.loads((root / "taxonomy.json").read_text())
    assert isinstance(taxonomy, list)
    assert [e["synsetId"] for e in taxonomy] == list(SAMPLE_CATEGORIES)
    for entry in taxonomy:
        assert set(entry) == {"synsetId", "name", "children", "numInstances"}
        assert entry["name"].split(",")[0].strip() == SAMPLE_CATEGORIES[entry["synsetId"]]
        assert entry["children"] == []
        assert entry["numInstances"] == COUNT

    on_disk = sorted(f"{p.parent.parent.name}/{p.parent.name}" for p in root.glob("*/*/models"))
    assert on_disk == models
    for synset in SAMPLE_CATEGORIES:
        assert sum(m.startswith(synset + "/") for m in models) == COUNT
    for model in models:
        synset, model_id = model.split("/")
        assert re.fullmatch(r"[0-9a-f]{32}", model_id)
        assert {p.name for p in (root / model / "models").iterdir()} == FILES


def test_metadata_json_describes_the_mesh(tree):
    root, models = tree
    for model in models:
        folder = root / model / "models"
        info = json.loads((folder / "model_normalized.json").read_text())
        v_lines = _v_lines(_obj(root, model).read_text())
        coords = np.array([line.split()[1:] for line in v_lines], dtype=float)
        assert info["id"] == model.split("/")[1]
        assert info["numVertices"] == len(coords)
        np.testing.assert_allclose(info["min"], coords.min(axis=0), atol=1e-6)
        np.testing.assert_allclose(info["max"], coords.max(axis=0), atol=1e-6)
        assert np.all(np.array(info["min"]) < info["centroid"])
        assert np.all(np.array(info["centroid"]) < info["max"])


def test_same_seed_is_byte_identical_and_other_seed_differs(tree, tmp_path):
    root, models = tree
    again = tmp_path / "again"
    assert write_sample_tree(again, count=COUNT, seed=0) == models
    assert _snapshot(again) == _snapshot(root)

    other = write_sample_tree(tmp_path / "other", count=1, seed=1)
    assert not set(other) & set(models)
    first = [m for m in models if m.startswith(CHAIR)][0]
    other_chair = [m for m in other if m.startswith(CHAIR)][0]
    assert _obj(tmp_path / "other", other_chair).read_bytes() != _obj(root, first).read_bytes()


def test_rewrite_overwrites_sample_files_and_keeps_others(tmp_path):
    models = write_sample_tree(tmp_path, count=1, seed=3)
    before = _snapshot(tmp_path)
    _obj(tmp_path, models[0]).write_text("garbage\n")
    (tmp_path / "notes.txt").write_text("keep me\n")
    assert write_sample_tree(tmp_path, count=1, seed=3) == models
    after = _snapshot(tmp_path)
    assert after.pop("notes.txt") == b"keep me\n"
    assert after == before


def test_count_zero_and_negative(tmp_path):
    assert write_sample_tree(tmp_path, count=0) == []
    taxonomy = json.loads((tmp_path / "taxonomy.json").read_text())
    assert [e["numInstances"] for e in taxonomy] == [0] * len(SAMPLE_CATEGORIES)
    with pytest.raises(ValueError):
        write_sample_tree(tmp_path, count=-1)


def test_obj_looks_like_a_shapenet_export(tree):
    root, models = tree
    for model in models:
        path = _obj(root, model)
        text = path.read_text()
        lines = text.splitlines()
        assert lines[0].startswith("#")
        assert "mtllib model_normalized.mtl" in lines
        heads = {line.split(" ", 1)[0] for line in lines if line}
        assert {"v", "vt", "vn", "f", "o", "g", "usemtl"} <= heads

        faces = [line.split()[1:] for line in lines if line.startswith("f ")]
        assert all(re.fullmatch(r"\d+/\d+/\d+", c) for f in faces for c in f)
        sizes = np.array([len(f) for f in faces])
        assert set(np.unique(sizes)) == {3, 4}, "mostly triangles, some quads"
        assert (sizes == 3).sum() > (sizes == 4).sum()
        assert len({line for line in lines if line.startswith("o ")}) >= 3

        # Every material used is defined; the texture it names is not there to load.
        mtl = (path.parent / "model_normalized.mtl").read_text()
        defined = set(re.findall(r"^newmtl (\S+)", mtl, flags=re.M))
        used = set(re.findall(r"^usemtl (\S+)", text, flags=re.M))
        assert used and used <= defined
        assert re.findall(r"^Kd ", mtl, flags=re.M)
        textures = re.findall(r"^map_Kd (\S+)", mtl, flags=re.M)
        assert textures and not any((path.parent / t).exists() for t in textures)


def test_meshes_load_with_split_seams_and_budgeted_faces(tree):
    root, models = tree
    for model in models:
        path = _obj(root, model)
        mesh = _load(path)
        assert 1500 <= len(mesh.faces) <= 8000, (model, len(mesh.faces))
        # Seams are split: welding exactly equal positions removes vertices, and the
        # file itself repeats the same position as the same text.
        assert len(np.unique(mesh.vertices, axis=0)) < len(mesh.vertices)
        v_lines = _v_lines(path.read_text())
        assert len(set(v_lines)) < len(v_lines)
        # Every face corner refers to a written vertex.
        assert mesh.faces.max() < len(mesh.vertices)


def test_y_up_and_not_unit_normalized(tree):
    root, models = tree
    diagonals, centers = [], []
    for model in models:
        mesh = _load(_obj(root, model))
        extents = mesh.extents
        if model.split("/")[0] in (CHAIR, LAMP):
            assert extents[1] > extents.min(), (model, extents)
        if model.startswith(LAMP):
            assert np.argmax(extents) == 1, "lamps are tall along Y"
        diagonals.append(np.linalg.norm(extents))
        centers.append(mesh.bounds.mean(axis=0))
    diagonals = np.array(diagonals)
    assert diagonals.max() / diagonals.min() > 1.5
    assert np.abs(diagonals - 1.0).max() > 0.1
    assert np.linalg.norm(centers, axis=1).max() > 0.01


def test_parts_are_wound_outwards(tree):
    root, models = tree
    closed = 0
    total = 0
    for model in models:
        parts = _parts(_obj(root, model))
        assert len(parts) >= 3
        for name, part in parts.items():
            total += 1
            # Normals point away from the part's own centre (open shades included).
            offsets = part.triangles_center - part.centroid
            outward = np.einsum("ij,ij->i", part.face_normals, offsets)
            assert np.sum(outward * part.area_faces) > 0, (model, name)
            if part.is_watertight:
                closed += 1
                assert part.volume > 0, (model, name)
    assert closed >= 0.8 * total


def test_flat_parts_are_over_tessellated_and_some_lamps_are_smooth(tree):
    root, models = tree
    smooth_lamps = 0
    for model in models:
        parts = _parts(_obj(root, model))
        angles = {name: np.degrees(p.face_adjacency_angles) for name, p in parts.items()}
        # Genuinely curved: thousands of faces, every neighbour pair bent a little.
        curved = [
            name
            for name, p in parts.items()
            if len(p.faces) >= 3000 and np.median(angles[name]) > 0.5 and angles[name].max() < 10.0
        ]
        if model.startswith(LAMP) and curved:
            smooth_lamps += 1
            # The curved shade is a sizeable part of the model, not a tiny bead.
            size = max(np.linalg.norm(p.extents) for p in parts.values())
            assert np.linalg.norm(parts[curved[0]].extents) > 0.3 * size
        else:
            # Mostly coplanar neighbours: a planar decimation has real work to do.
            assert not curved, model
            every = np.concatenate(list(angles.values()))
            assert np.mean(every < 0.1) > 0.7, model
    assert smooth_lamps >= 1
