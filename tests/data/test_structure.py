"""The structural checks that tell generated meshes from triangle soups, and `evaluate generation`
reporting them: real shapes pass, soups fail, each fault is named."""

import json

import numpy as np
import pytest
import trimesh

from meshgpt_data.formats.tokenized import TokenizedDataset
from meshgpt_data.mesh.quantize import dequantize
from meshgpt_data.mesh.structure import (MIN_MANIFOLD_EDGE_SHARE, manifold_edge_share, soup_structure,
                                         summarize)
from meshgpt_data.mesh.reading import obj_text


def soup(mesh: trimesh.Trimesh) -> np.ndarray:
    return np.asarray(mesh.vertices)[np.asarray(mesh.faces)]  # (F, 3, 3)


def random_soups(count: int, faces: tuple[int, int], seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.random((int(rng.integers(*faces)), 3, 3)) for _ in range(count)]


def test_closed_shapes_are_valid_and_soups_are_not():
    for mesh in (trimesh.creation.box(), trimesh.creation.icosphere(subdivisions=1),
                 trimesh.creation.cylinder(radius=0.3, height=1.0, sections=8)):
        s = soup_structure(soup(mesh))
        assert s["valid"] and s["reason"] is None and s["manifold_edge_share"] == 1.0
        assert s["merged_vertices"] == len(mesh.vertices) and s["merged_faces"] == len(mesh.faces)
    box = soup_structure(soup(trimesh.creation.box()))
    assert box["vertices_per_face"] == pytest.approx(8 / 12)
    # The soups of a GPT that has learnt nothing: disconnected triangles, 15-33 of them.
    for corners in random_soups(32, (15, 34)):
        s = soup_structure(corners)
        assert not s["valid"] and s["reason"] == "not_manifold" and s["manifold_edge_share"] == 0.0
        assert s["vertices_per_face"] > 2.5  # 3 for disconnected triangles, less where the merge joins corners


def test_each_fault_is_named():
    box = soup(trimesh.creation.box())
    assert soup_structure(box, ended=False)["reason"] == "not_ended"
    assert soup_structure(box, ended=None)["valid"]  # unknown (a mesh from elsewhere) counts as ended
    assert soup_structure(box[:3])["reason"] == "too_few_faces"
    twice = np.concatenate([box, box[:1, ::-1]])  # one face again, other winding
    assert soup_structure(twice)["reason"] == "duplicate_face" and soup_structure(twice)["duplicate_faces"] == 1
    collapsed = box.copy()
    collapsed[0, 1] = collapsed[0, 0]  # two corners at one vertex
    s = soup_structure(collapsed)
    assert s["reason"] == "repeated_vertex" and s["repeated_vertex_faces"] == 1
    # An open surface: half of a box's faces keep only some of their edges shared.
    half = soup_structure(box[:6])
    assert half["manifold_edge_share"] < MIN_MANIFOLD_EDGE_SHARE and half["reason"] == "not_manifold"


def test_the_close_vertex_merge_closes_one_bin_cracks_and_zero_area_faces_are_allowed():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    v = sphere.vertices / 2.0
    corners = np.round((v[sphere.faces] + 0.5) * 127) / 127  # on a 7-bit-like grid
    rng = np.random.default_rng(0)
    cracked = corners.copy()
    hit = rng.random(cracked.shape[:2]) < 0.2  # a fifth of the corners one bin off along x
    cracked[..., 0] += hit / 127
    welded_only = soup_structure(cracked, merge=0.0)
    assert not welded_only["valid"]
    merged = soup_structure(cracked)
    assert merged["valid"] and merged["manifold_edge_share"] == 1.0
    # A zero-area face with three distinct vertices (a collinear sliver) is not a fault.
    box = soup(trimesh.creation.box())
    sliver = np.array([[box[0, 0], (box[0, 0] + box[0, 1]) / 2, box[0, 1]]])
    s = soup_structure(np.concatenate([box, sliver]))
    assert s["repeated_vertex_faces"] == 0 and s["reason"] in (None, "not_manifold")


def test_summary_counts_reasons_and_quantiles():
    records = [soup_structure(c) for c in random_soups(5, (15, 20))] + [soup_structure(soup(trimesh.creation.box()))]
    s = summarize(records)
    assert (s["meshes"], s["valid"]) == (6, 1) and s["valid_share"] == pytest.approx(1 / 6)
    assert s["reasons"]["not_manifold"] == 5
    assert s["manifold_edge_share"]["median"] == 0.0 and s["manifold_edge_share"]["p90"] > 0.0


def test_real_tokenized_meshes_pass(tokenized):
    ds = TokenizedDataset(tokenized)
    records = [soup_structure(dequantize(m.vertices, ds.levels)[m.faces]) for m in ds]
    s = summarize(records)
    # The positive control: the stored meshes of the sample tree (decimated, 7-bit) are shapes;
    # an open lamp shade (a surface of revolution without caps) has 0.77 of its edge uses on
    # two-face edges.
    assert s["valid_share"] >= 0.8 and s["manifold_edge_share"]["median"] >= 0.95
    assert s["vertices_per_face"]["median"] < 1.0


def test_evaluate_generation_reports_structure_and_metrics_over_valid_samples(tokenized, tmp_path):
    from meshgpt_model.evaluate.shape_metrics import evaluate_generation, markdown_table

    samples = tmp_path / "samples"
    samples.mkdir()
    ds = TokenizedDataset(tokenized, category=["table", "bench"])  # closed shapes
    shapes = [(dequantize(m.vertices, ds.levels), m.faces) for m in ds][:3]
    for i, (v, f) in enumerate(shapes):  # real shapes, described by no manifest
        (samples / f"shape-{i}.obj").write_text(obj_text(v, f, "shape"))
    records = []
    for i, corners in enumerate(random_soups(4, (15, 30))):  # soups, with a manifest as `sample` writes it
        v = corners.reshape(-1, 3)
        f = np.arange(len(v)).reshape(-1, 3)
        (samples / f"soup-{i}.obj").write_text(obj_text(v, f, "soup"))
        records.append({"file": f"soup-{i}.obj", "ended": True, "structure": soup_structure(corners)})
    # A manifest entry overrides what the written file shows: shape-2 did not end with END.
    v, f = shapes[2]
    records.append({"file": "shape-2.obj", "ended": False, "structure": soup_structure(v[f], ended=False)})
    (samples / "manifest.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))

    report = evaluate_generation(samples, tokenized, split="test", progress=False)
    g = report.overall["structure"]["generated"]
    assert (g["meshes"], g["valid"]) == (7, 2) and g["reasons"]["not_manifold"] == 4 and g["reasons"]["not_ended"] == 1
    assert report.overall["valid_share"] == pytest.approx(2 / 7)
    assert report.overall["structure"]["reference"]["meshes"] == report.overall["reference"]
    assert report.overall["generated"] == 7 and report.overall["valid"]["generated"] == 2
    assert report.overall["valid"]["reference"] == report.overall["reference"]
    table = markdown_table(report)
    assert "All, valid samples only" in table and "2 of 7 generated" in table
    # Only soups: nothing valid, so no row over valid samples.
    only = tmp_path / "soups"
    only.mkdir()
    for i, corners in enumerate(random_soups(3, (15, 30), seed=1)):
        v = corners.reshape(-1, 3)
        (only / f"soup-{i}.obj").write_text(obj_text(v, np.arange(len(v)).reshape(-1, 3), "soup"))
    report = evaluate_generation(only, tokenized, split="test", progress=False)
    assert report.overall["valid_share"] == 0.0 and report.overall["valid"] is None
