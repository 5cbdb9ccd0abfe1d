"""From decoded logits to a scored mesh: the merge radius in grid bins, the per-vertex decoding
rule, and validity after the authors' cleanup."""

import json

import numpy as np
import pytest
import trimesh

from meshgpt_data.mesh.geometry import merge_close_vertices
from meshgpt_data.mesh.quantize import dequantize
from meshgpt_data.mesh.structure import merge_fraction, soup_structure, summarize


def grid_box(levels: int) -> np.ndarray:
    """A box of about the unit shape's size (longest side 1, as the data are normalised) on a
    grid of ``levels`` bins: ``(12, 3, 3)`` int bins."""
    box = trimesh.creation.box(extents=(0.96, 0.8, 0.6))
    q = np.floor((np.asarray(box.vertices) + 0.5) * levels).astype(np.int64).clip(0, levels - 1)
    return q[np.asarray(box.faces)]


def one_bin_crack(corners: np.ndarray) -> np.ndarray:
    """The same soup with one corner of one face one bin off along x: the vertex it shares with
    its neighbours decodes to two positions."""
    cracked = corners.copy()
    cracked[0, 0, 0] += 1
    return cracked


# -- the close-vertex merge is a number of bins ------------------------------------------------------


def test_the_merge_radius_is_the_authors_at_128_levels_and_the_same_bins_on_coarser_grids():
    assert merge_fraction(128) == pytest.approx(0.01)
    assert merge_fraction(32) == pytest.approx(0.04)
    assert merge_fraction(64, 0.02) == pytest.approx(0.04)
    with pytest.raises(ValueError, match="levels"):
        merge_fraction(1)
    with pytest.raises(ValueError, match="fraction"):
        merge_fraction(32, -0.1)


def test_a_one_bin_crack_closes_at_32_levels_as_at_128():
    for levels in (32, 128):
        corners = dequantize(one_bin_crack(grid_box(levels)).reshape(-1, 3), levels).reshape(-1, 3, 3)
        assert soup_structure(corners, levels=levels, merge=0.0)["manifold_edge_share"] < 1.0  # the crack
        s = soup_structure(corners, levels=levels)
        assert s["valid"] and s["manifold_edge_share"] == 1.0 and s["merged_vertices"] == 8, levels
    # the radius stated in units of the diagonal alone (1 % at any grid) is half a bin at 32 levels
    corners = dequantize(one_bin_crack(grid_box(32)).reshape(-1, 3), 32).reshape(-1, 3, 3)
    assert soup_structure(corners, levels=128)["manifold_edge_share"] < 1.0


def test_sampling_merges_a_one_bin_crack_at_32_levels():
    from meshgpt_data.mesh.structure import soup_to_mesh

    coords = one_bin_crack(grid_box(32)).reshape(-1, 9)
    v, f = soup_to_mesh(coords, 32)
    assert trimesh.Trimesh(v, f, process=False).is_watertight and len(v) == 8
    v0, f0 = soup_to_mesh(coords, 32, merge_distance=0.0)
    assert not trimesh.Trimesh(v0, f0, process=False).is_watertight


def test_at_128_levels_the_merge_is_one_percent_of_the_diagonal_as_before():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(3)
    corners = np.asarray(sphere.vertices)[np.asarray(sphere.faces)] / 2 + rng.normal(0, 0.004, (320, 3, 3))
    s = soup_structure(corners, levels=128)
    # the same merge computed here: 1 % of the used vertices' bounding-box diagonal
    welded, inverse = np.unique(corners.reshape(-1, 3), axis=0, return_inverse=True)
    diagonal = np.linalg.norm(welded.max(0) - welded.min(0))
    v, f = merge_close_vertices(welded, inverse.reshape(-1, 3), 0.01 * diagonal)
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    f = np.unique(np.sort(f, 1), axis=0)
    assert s["merged_faces"] == len(f) and s["merged_vertices"] == len(np.unique(f))


def test_evaluate_generation_scores_exported_shapes_with_the_grids_merge(tmp_path):
    """A mesh without a manifest (an export, the held-out control) is checked on the reference's
    grid: a one-bin crack at 32 levels closes."""
    from meshgpt_model.evaluate.shape_metrics import sample_structures

    corners = dequantize(one_bin_crack(grid_box(32)).reshape(-1, 3), 32).reshape(-1, 3, 3)
    items = [("crack.obj", "box", corners.reshape(-1, 3), np.arange(36).reshape(12, 3))]
    assert sample_structures(tmp_path, items, levels=32)["crack.obj"]["manifold_edge_share"] == 1.0
    assert sample_structures(tmp_path, items, levels=128)["crack.obj"]["manifold_edge_share"] < 1.0


# -- validity after the authors' cleanup -------------------------------------------------------------


def test_cleanup_validity_forgives_what_meshlab_removes_and_nothing_else():
    box = dequantize(grid_box(128).reshape(-1, 3), 128).reshape(-1, 3, 3)
    repeated = np.concatenate([box, box[:1].copy()])
    repeated[-1, 1] = repeated[-1, 0]  # a face that names one vertex twice
    twice = np.concatenate([box, box[:1, ::-1]])
    for corners, reason in ((repeated, "repeated_vertex"), (twice, "duplicate_face")):
        s = soup_structure(corners)
        assert not s["valid"] and s["reason"] == reason and s["valid_cleaned"]
    assert soup_structure(box)["valid"] and soup_structure(box)["valid_cleaned"]
    assert not soup_structure(box, ended=False)["valid_cleaned"]  # a sequence cut at the limit stays cut
    half = soup_structure(box[:6])
    assert not half["valid_cleaned"]  # an open surface is not closed by the cleanup
    rng = np.random.default_rng(0)
    soups = [soup_structure(rng.random((20, 3, 3))) for _ in range(8)]
    assert not any(s["valid_cleaned"] for s in soups)
    summary = summarize([soup_structure(repeated), soup_structure(box)] + soups)
    assert summary["valid_share"] == pytest.approx(1 / 10) and summary["valid_share_cleaned"] == pytest.approx(2 / 10)
    old = {k: v for k, v in soup_structure(box).items() if k != "valid_cleaned"}  # a record from before
    assert summarize([old])["valid_share_cleaned"] is None


# -- the per-vertex decoding rule -------------------------------------------------------------------


def log_probs_for(bins: np.ndarray, levels: int = 32, peak: float = 4.0, second: np.ndarray | None = None,
                  second_gap: float = 1.0) -> np.ndarray:
    """``(F, 3, 3, levels)`` log-probabilities peaked on ``bins (F, 3, 3)`` (``second``: a
    runner-up bin per entry, ``second_gap`` below the peak)."""
    logits = np.zeros(bins.shape + (levels,))
    np.put_along_axis(logits, bins[..., None], peak, -1)
    if second is not None:
        np.put_along_axis(logits, second[..., None], peak - second_gap, -1)
    return logits - np.log(np.exp(logits).sum(-1, keepdims=True))


def test_a_shared_code_tuple_decodes_to_one_position():
    from meshgpt_model.nn.vertex_decoding import corner_bins, vertex_bins

    codes = np.array([[[1, 1], [2, 2], [3, 3]], [[1, 1], [3, 3], [4, 4]]])  # tuple (1, 1) in both faces
    bins = np.array([[[5, 5, 5], [9, 5, 5], [5, 9, 5]], [[6, 5, 5], [5, 9, 5], [9, 9, 5]]])
    lp = log_probs_for(bins)
    lp[0, 0] = log_probs_for(bins[:1, :1], peak=8.0)[0, 0]  # face 0 is surer of tuple (1, 1): x = 5 wins
    by_corner = corner_bins(lp).reshape(2, 3, 3)
    assert not np.array_equal(by_corner[0, 0], by_corner[1, 0])  # the crack of the paper's rule
    by_vertex = vertex_bins(codes, lp).reshape(2, 3, 3)
    assert np.array_equal(by_vertex[0, 0], by_vertex[1, 0]) and by_vertex[0, 0].tolist() == [5, 5, 5]
    assert np.array_equal(by_vertex[0, 2], by_vertex[1, 1])  # tuple (3, 3) too
    assert by_vertex[1, 2].tolist() == [9, 9, 5]


def test_a_face_never_gets_one_bin_twice_when_the_logits_allow_distinct_ones():
    from meshgpt_model.nn.vertex_decoding import corner_bins, vertex_bins

    codes = np.array([[[1], [2], [3]]])
    bins = np.array([[[4, 4, 4], [4, 4, 4], [8, 4, 4]]])  # tuples 1 and 2 argmax to one bin
    second = np.array([[[3, 3, 3], [4, 5, 4], [7, 4, 4]]])
    lp = log_probs_for(bins, second=second)
    lp[0, 1] = log_probs_for(bins[:, 1:2], peak=2.0, second=second[:, 1:2], second_gap=0.3)[0, 0]  # tuple 2 less sure
    assert (corner_bins(lp).reshape(3, 3)[0] == corner_bins(lp).reshape(3, 3)[1]).all()
    out = vertex_bins(codes, lp).reshape(3, 3)
    assert out[0].tolist() == [4, 4, 4]  # the surer vertex keeps its bin
    assert out[1].tolist() == [4, 5, 4]  # the other takes its best free position
    assert len({tuple(c) for c in out}) == 3


def test_a_tuple_named_twice_in_a_face_decodes_from_each_corner():
    from meshgpt_model.nn.vertex_decoding import vertex_bins, vertex_keys

    codes = np.array([[[7, 7], [7, 7], [2, 2]], [[7, 7], [2, 2], [5, 5]]])
    keys = vertex_keys(codes)
    assert keys[0] == keys[3] and keys[1] not in (keys[0], keys[2]) and keys[2] == keys[4]
    bins = np.array([[[1, 1, 1], [3, 1, 1], [1, 3, 1]], [[1, 1, 1], [1, 3, 1], [3, 3, 1]]])
    out = vertex_bins(codes, log_probs_for(bins)).reshape(2, 3, 3)
    assert out[0, 0].tolist() == [1, 1, 1] and out[0, 1].tolist() == [3, 1, 1]


def test_without_conflicts_the_vertex_rule_is_the_argmax():
    from meshgpt_model.nn.vertex_decoding import corner_bins, decode_bins, vertex_bins

    f = 30
    codes = np.arange(f * 3).reshape(f, 3, 1)  # every corner its own vertex
    distinct = np.zeros((f, 3, 3, 32))
    for face in range(f):  # well-separated argmaxes: nothing to resolve
        for c in range(3):
            distinct[face, c, :, :] = -10.0
            distinct[face, c, 0, 3 * c + 1] = 0.0
            distinct[face, c, 1:, face % 32] = 0.0
    assert np.array_equal(vertex_bins(codes, distinct), corner_bins(distinct))
    assert np.array_equal(decode_bins("vertex", codes, distinct), vertex_bins(codes, distinct))
    with pytest.raises(ValueError, match="rule"):
        decode_bins("nearest", codes, distinct)


def test_the_autoencoder_decodes_by_either_rule():
    torch = pytest.importorskip("torch")
    from meshgpt_model.nn.autoencoder import AutoencoderConfig, MeshAutoencoder

    torch.manual_seed(0)
    model = MeshAutoencoder(AutoencoderConfig.preset("micro")).eval()
    rng = np.random.default_rng(0)
    vertex_codes = rng.integers(0, 1024, size=(20, 3))  # 20 vertices, 3 levels each
    faces = np.array([rng.choice(20, 3, replace=False) for _ in range(24)])
    codes = torch.from_numpy(vertex_codes[faces].reshape(1, 24, 9))
    mask = torch.ones(1, 24, dtype=torch.bool)
    with torch.no_grad():
        corner = model.decode_codes(codes, mask)["coordinates"][0].numpy().reshape(24, 3, 3)
        vertex = model.decode_codes(codes, mask, rule="vertex")["coordinates"][0].numpy().reshape(24, 3, 3)
        with pytest.raises(ValueError, match="rule"):
            model.decode_codes(codes, mask, rule="median")
    positions: dict[int, set] = {}
    for face, ids in enumerate(faces):
        for c, v in enumerate(ids):
            positions.setdefault(int(v), set()).add(tuple(vertex[face, c]))
        assert len({tuple(x) for x in vertex[face]}) == 3  # three distinct positions per face
    assert all(len(p) == 1 for p in positions.values())  # one position per vertex
    assert corner.shape == vertex.shape


@pytest.mark.slow
def test_sample_records_its_decoding_rule_and_the_sequences_do_not_depend_on_it(tmp_path, tokenized):
    pytest.importorskip("torch")
    from typer.testing import CliRunner

    from meshgpt_model.cli import app

    runner = CliRunner()
    common = ["--preset", "tiny", "--batch-size", "2", "--device", "cpu", "--max-steps", "2"]
    ae, gpt = tmp_path / "ae", tmp_path / "gpt"
    assert runner.invoke(app, ["train", "autoencoder", "--data", str(tokenized), "--out", str(ae), *common]).exit_code == 0
    r = runner.invoke(app, ["train", "gpt", "--data", str(tokenized), "--autoencoder", str(ae), "--out", str(gpt), *common])
    assert r.exit_code == 0, r.output
    manifests = {}
    for rule in ("corner", "vertex"):
        out = tmp_path / rule
        r = runner.invoke(app, ["sample", str(gpt), "--out", str(out), "--num", "2", "--max-faces", "12",
                                "--device", "cpu", "--decode", rule, "--no-progress"])
        assert r.exit_code == 0, r.output
        manifests[rule] = [json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()]
    assert [m["decode"] for m in manifests["vertex"]] == ["vertex", "vertex"]
    assert [m["tokens"] for m in manifests["corner"]] == [m["tokens"] for m in manifests["vertex"]]
    for m in manifests["vertex"]:  # corners of a face on distinct positions
        assert m["structure"]["faces"] > 0 and m["structure"]["repeated_vertex_faces"] == 0
    r = runner.invoke(app, ["sample", str(gpt), "--out", str(tmp_path / "x"), "--decode", "nearest"])
    assert r.exit_code == 2
    # a folder holding an earlier run's meshes is refused, then replaced with --overwrite
    again = ["sample", str(gpt), "--out", str(tmp_path / "corner"), "--num", "1", "--max-faces", "12", "--device", "cpu",
             "--no-progress"]
    r = runner.invoke(app, again)
    assert r.exit_code == 2 and "not empty" in r.output
    r = runner.invoke(app, again + ["--overwrite"])
    assert r.exit_code == 0, r.output
    assert len((tmp_path / "corner" / "manifest.jsonl").read_text().splitlines()) == 1  # replaced, not merged
