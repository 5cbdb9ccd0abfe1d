"""Our shards as meshgpt-pytorch's inputs (meshgpt_model.train.peer): exact bins, its face graph,
its padding; and one training step of its models on them in its own pinned environment
(bench/peer_venv.sh, constraints/peer.txt)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from meshgpt_data.formats.tokenized import TokenizedDataset  # noqa: E402
from meshgpt_model.train.peer import (PeerDataset, peer_bins, peer_collate, peer_face_edges,  # noqa: E402
                                      peer_vertices)

ROOT = Path(__file__).resolve().parents[2]


def peer_python() -> Path | None:
    """The peer's interpreter: $MESHGPT_PEER_PYTHON, else .peer/ in the repository (what .ci/run
    builds with bench/peer_venv.sh)."""
    given = os.environ.get("MESHGPT_PEER_PYTHON")
    path = Path(given) if given else ROOT / ".peer" / "bin" / "python"
    return path if path.is_file() else None


def test_items_carry_our_bins_our_faces_and_the_peers_face_graph(tokenized):
    data = PeerDataset(tokenized, split="train")
    ds = TokenizedDataset(tokenized, split="train")
    assert len(data) == len(ds) > 0 and data.ids == [m.id for m in ds]
    for i in range(len(data)):
        item, mesh = data[i], ds[i]
        v = item["vertices"].numpy()
        assert v.dtype == np.float32 and v.min() > -1.0 and v.max() < 1.0
        assert np.array_equal(peer_bins(v, data.levels), mesh.vertices)  # the peer's discretize gives our bins
        assert torch.equal(item["faces"], torch.from_numpy(mesh.faces.astype(np.int64)))
        edges = item["face_edges"].numpy()
        pairs = {tuple(e) for e in edges.tolist()}
        assert all((j, i) in pairs for i, j in pairs)  # both directions
        assert all((f, f) in pairs for f in range(len(mesh.faces)))  # each face with itself
        assert len(pairs) == len(edges) == 2 * len(mesh.adjacency) + len(mesh.faces)
        assert edges.tolist() == sorted(edges.tolist())  # row-major, as the peer derives them


def test_face_edges_are_the_faces_that_share_an_edge_computed_independently():
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [5, 6, 7]])  # a fan of three and a lone face
    shared = [(i, j) for i in range(4) for j in range(4) if len(set(faces[i]) & set(faces[j])) >= 2]
    assert peer_face_edges(np.array([[0, 1], [1, 2]]), 4).tolist() == [list(p) for p in shared]
    with pytest.raises(ValueError, match="outside"):
        peer_face_edges(np.array([[0, 4]]), 4)


def test_bin_centres_round_trip_at_every_grid_and_bad_bins_are_refused():
    for levels in (8, 32, 128):
        q = np.stack(np.meshgrid(*[np.arange(levels)] * 3, indexing="ij"), -1).reshape(-1, 3)
        assert np.array_equal(peer_bins(peer_vertices(q, levels), levels), q)
    with pytest.raises(ValueError, match="0..31"):
        peer_vertices(np.array([[0, 0, 32]]), 32)


def test_collate_pads_with_the_peers_pad_id(tokenized):
    data = PeerDataset(tokenized, split="train")
    a, b = data[0], data[1]
    batch = peer_collate([a, b])
    longest = max(len(a["faces"]), len(b["faces"]))
    assert batch["faces"].shape == (2, longest, 3)
    short = 0 if len(a["faces"]) < longest else 1
    n = len((a, b)[short]["faces"])
    assert (batch["faces"][short, n:] == -1).all() and (batch["faces"][short, :n] >= 0).all()
    with pytest.raises(ValueError, match="no items"):
        peer_collate([])


@pytest.mark.slow
def test_meshgpt_pytorch_trains_one_step_on_our_shards(tokenized, tmp_path):
    python = peer_python()
    if python is None:
        pytest.skip("no meshgpt-pytorch environment: bash bench/peer_venv.sh .peer (or set MESHGPT_PEER_PYTHON)")
    items = tmp_path / "items.npz"
    script = str(ROOT / "bench" / "peer_meshgpt_pytorch.py")
    r = subprocess.run([sys.executable, script, "export", str(tokenized), "--split", "train", "--out", str(items)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([str(python), script, "step", str(items), "--meshes", "2"], capture_output=True, text=True,
                       timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads(r.stdout.strip().splitlines()[-1])
    assert report["meshgpt_pytorch"] == "1.8.1" and report["meshes"] == 2
    assert report["same_bins"] and report["same_face_edges"]  # checked by the peer's own functions
    for name in ("autoencoder", "transformer"):
        step = report[name]
        assert step["finite"] and step["parameters"] > 0 and step["parameters_moved"] == step["parameters"], step


def test_peer_samples_are_written_and_checked_as_ours(tmp_path):
    from meshgpt_model.inference.peer import write_peer_samples

    # a closed tetrahedron on a 32-level grid, and the same faces never ended
    v = np.array([[0, 0, 0], [31, 0, 0], [0, 31, 0], [0, 0, 31]])
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    soup = v[faces].reshape(-1, 9)
    assert write_peer_samples([soup, soup, soup[:0]], [True, False, True], 32, tmp_path / "s") == 3
    recs = [json.loads(x) for x in (tmp_path / "s" / "manifest.jsonl").read_text().splitlines()]
    assert [r["structure"]["valid"] for r in recs] == [True, False, False]
    assert recs[1]["structure"]["reason"] == "not_ended" and recs[2]["faces"] == 0
    assert (tmp_path / "s" / "sample-0000.obj").read_text().count("\nf ") == 4
    with pytest.raises(ValueError, match="outside 0..31"):
        write_peer_samples([soup + 1], [True], 32, tmp_path / "bad")
    with pytest.raises(ValueError, match="ended flags"):
        write_peer_samples([soup], [], 32, tmp_path / "bad")
