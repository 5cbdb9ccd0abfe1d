"""MeshGPT's encoder-decoder (meshgpt_model.nn.autoencoder) on tiny meshes, tiny preset, CPU.

Invariants first: the graph encoder is equivariant to face order, vertex averaging shares codes
between faces at a vertex, padding does not leak into a mesh's result, eval mode leaves the
codebook alone, a checkpoint reloads bit for bit, and a few optimizer steps lower the loss.
"""

import json
import math

import numpy as np
import pytest
import torch
import trimesh
from safetensors import safe_open

from meshgpt_data.mesh.quantize import dequantize as dequantize_numpy
from meshgpt_model.nn.autoencoder import (
    AutoencoderConfig,
    MeshAutoencoder,
    face_coordinates,
    smoothing_matrix,
)
from meshgpt_model.nn.checkpoints import CONFIG_FILE, WEIGHTS_FILE
from meshgpt_model.nn.encoder import batch_face_graph
from meshgpt_model.nn.features import dequantize, face_feature_dim, face_features
from meshgpt_model.train.data import collate_meshes
from train_helpers import trimesh_item as mesh_item

TINY = AutoencoderConfig.preset("tiny")


@pytest.fixture(scope="module")
def box():
    return mesh_item(trimesh.creation.box(extents=(1.0, 0.6, 0.8)), 0)  # 12 faces


@pytest.fixture(scope="module")
def sphere():
    return mesh_item(trimesh.creation.icosphere(subdivisions=1), 1)  # 80 faces


def tiny_model(seed: int = 0) -> MeshAutoencoder:
    torch.manual_seed(seed)
    return MeshAutoencoder(TINY)


def warmed_up(batch: dict, steps: int = 2, seed: int = 0) -> MeshAutoencoder:
    """A tiny model after a few training steps: k-means-initialised codebook, batch-norm running
    statistics away from their defaults. Returned in eval mode."""
    model = tiny_model(seed)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for _ in range(steps):
        out = model(batch)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
    return model.eval()


# ------------------------------------------------------------------------------------------
# Config
# ------------------------------------------------------------------------------------------


def test_paper_preset_has_the_papers_numbers():
    c = AutoencoderConfig.preset("paper")
    assert c == AutoencoderConfig()
    assert c.encoder_widths[-1] == 576 and c.code_dim == 192  # appendix: 576 = 3 x 192
    assert (c.codebook_size, c.rq_depth, c.codes_per_face) == (16384, 2, 6)
    assert (c.ema_decay, c.sample_temperature, c.commitment_weight) == (0.99, 0.1, 1.0)  # the paper's weight
    assert c.decoder_blocks == (3, 4, 6, 3)  # ResNet-34
    assert c.levels == 128


def test_config_round_trips_through_json_and_rejects_unknown_fields():
    for name in ("paper", "tiny"):
        c = AutoencoderConfig.preset(name)
        assert AutoencoderConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c
    with pytest.raises(ValueError, match="unknown"):
        AutoencoderConfig.from_dict({**TINY.to_dict(), "width": 3})
    with pytest.raises(ValueError, match="3 x code_dim"):
        AutoencoderConfig(encoder_widths=(64, 100), code_dim=32)
    with pytest.raises(ValueError, match="preset"):
        AutoencoderConfig.preset("huge")


# ------------------------------------------------------------------------------------------
# Features, graph batching, loss targets
# ------------------------------------------------------------------------------------------


def test_dequantize_matches_the_data_pipeline():
    q = np.array([[0, 1, 63], [64, 126, 127]])
    assert np.allclose(dequantize(torch.from_numpy(q), 128).numpy(), dequantize_numpy(q), atol=1e-7)


def test_face_features_of_a_right_triangle():
    tri = torch.tensor([[[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.0, 0.2, 0.0]]])  # (1, 3, 3)
    x = face_features(tri, num_frequencies=4)
    assert x.shape == (1, face_feature_dim(4)) == (1, 9 * 9 + 7)
    assert torch.allclose(x[0, :9], tri.flatten())  # raw coordinates first
    assert torch.allclose(x[0, 9:18], torch.sin(tri.flatten()))  # then sin at frequency 1
    normal, angles, area = x[0, -7:-4], x[0, -4:-1], x[0, -1]
    assert torch.allclose(normal, torch.tensor([0.0, 0.0, 1.0]))  # follows the winding
    assert torch.allclose(angles * math.pi, torch.tensor([math.pi / 2, math.pi / 4, math.pi / 4]))
    assert torch.isclose(area, torch.tensor(0.02 * 1e3))  # 0.2 * 0.2 / 2, scaled by AREA_SCALE


def test_batch_face_graph_offsets_and_symmetrises():
    face_mask = torch.tensor([[True, True, False], [True, True, True]])
    adjacency = torch.tensor([[[0, 1], [-1, -1]], [[0, 2], [1, 2]]])
    edges = batch_face_graph(face_mask, adjacency, torch.tensor([1, 2]))
    got = {tuple(e) for e in edges.T.tolist()}
    # mesh 1's faces are packed after mesh 0's two faces: 0 -> 2, 1 -> 3, 2 -> 4
    assert got == {(0, 1), (1, 0), (2, 4), (4, 2), (3, 4), (4, 3)}


def test_smoothed_targets_peak_at_the_true_bin():
    s = smoothing_matrix(128, (2.0, 10.0, 200.0, 10.0, 2.0))
    assert torch.allclose(s.sum(1), torch.ones(128))
    assert torch.equal(s.argmax(1), torch.arange(128))
    assert s[60, 61] == s[60, 59] > s[60, 62] > 0 and s[60, 63] == 0
    assert s[0, 0] > s[60, 60]  # mass cut off at the end of the range goes back to the rest


# ------------------------------------------------------------------------------------------
# Shapes
# ------------------------------------------------------------------------------------------


def test_shapes_through_every_layer(box, sphere):
    batch = collate_meshes([box, sphere])
    b, f = batch["face_mask"].shape
    n = int(batch["face_counts"].sum())
    model = tiny_model()
    c = model.config

    coords = face_coordinates(batch["vertices"], batch["faces"], batch["face_mask"])
    assert coords.shape == (b, f, 9) and (coords[~batch["face_mask"]] == -1).all()
    x = face_features(dequantize(coords[batch["face_mask"]], c.levels).reshape(-1, 3, 3), c.num_frequencies)
    assert x.shape == (n, face_feature_dim(c.num_frequencies))

    z = model.encode_faces(batch)
    assert z.shape == (n, 3 * c.code_dim)

    rows = torch.arange(b)[:, None, None]
    corner_ids = (rows * batch["vertices"].shape[1] + batch["faces"])[batch["face_mask"]]  # (N, 3)
    quantized, codes, commit = model.quantizer(z.reshape(n, 3, c.code_dim), corner_ids)
    assert quantized.shape == (n, 3, c.code_dim) and codes.shape == (n, 3, c.rq_depth) and commit.shape == ()
    assert codes.dtype == torch.int64 and 0 <= int(codes.min()) and int(codes.max()) < c.codebook_size

    embeddings = torch.zeros(b, f, 3 * c.code_dim)
    embeddings[batch["face_mask"]] = quantized.reshape(n, -1)
    assert model.decoder(embeddings, batch["face_mask"]).shape == (b, f, 9, c.levels)

    out = model(batch)
    assert out["logits"].shape == (b, f, 9, c.levels)
    assert out["codes"].shape == (b, f, c.codes_per_face) and (out["codes"][~batch["face_mask"]] == -1).all()
    for key in ("loss", "recon_loss", "commit_loss", "triangle_accuracy"):
        assert out[key].shape == () and torch.isfinite(out[key])


def test_paper_preset_shapes(box):
    torch.manual_seed(0)
    model = MeshAutoencoder(AutoencoderConfig.preset("paper"))
    batch = collate_meshes([box])
    assert model.encode_faces(batch).shape == (12, 576)
    assert model.quantizer.codebook.shape == (16384, 192)
    assert len(model.decoder.blocks) == 3 + 4 + 6 + 3
    out = model(batch)
    assert out["logits"].shape == (1, 12, 9, 128) and out["codes"].shape == (1, 12, 6)


# ------------------------------------------------------------------------------------------
# Invariants
# ------------------------------------------------------------------------------------------


def test_permuting_faces_permutes_encoder_output(sphere):
    model = warmed_up(collate_meshes([sphere]))
    perm = torch.randperm(len(sphere["faces"]), generator=torch.Generator().manual_seed(1))
    inverse = torch.argsort(perm)  # new index of old face i
    permuted = {**sphere, "faces": sphere["faces"][perm], "adjacency": inverse[sphere["adjacency"]]}

    z = model.encode_faces(collate_meshes([sphere]))
    z_permuted = model.encode_faces(collate_meshes([permuted]))
    assert torch.allclose(z_permuted, z[perm], atol=1e-5)
    assert not torch.allclose(z_permuted, z, atol=1e-3)  # the test would pass vacuously otherwise
    # (Codes are not compared: neighbour means summed in another order differ by ~1e-7, enough
    # to flip a near-tie between two codes of a codebook k-means-initialised from 42 vectors.)


def test_faces_at_a_shared_vertex_get_identical_corner_codes(box, sphere):
    batch = collate_meshes([box, sphere])
    model = tiny_model()  # train mode: stochastic sampling happens per vertex, after averaging
    for _ in range(2):
        codes = model(batch)["codes"]
        depth = model.config.rq_depth
        for b, item in enumerate([box, sphere]):
            faces = item["faces"]
            corner_codes = codes[b, : len(faces)].reshape(len(faces), 3, depth)  # (F, 3, 2)
            for v in range(len(item["vertices"])):
                at_v = corner_codes[faces == v]  # (corners at v, 2)
                assert len(at_v) >= 3  # closed meshes: every vertex has several faces
                assert (at_v == at_v[0]).all(), f"mesh {b} vertex {v} has corners with different codes"


def test_quantizer_input_is_the_mean_of_corner_features(sphere):
    model = tiny_model()
    seen = {}
    model.quantizer.rvq.register_forward_hook(lambda mod, args, out: seen.update(z=args[0][0]))
    batch = collate_meshes([sphere])
    z = model.encode_faces(batch).reshape(-1, 3, model.config.code_dim)  # (F, 3, d)
    model.quantizer(z, sphere["faces"])
    faces = sphere["faces"]
    expected = torch.stack([z[faces == v].mean(0) for v in range(len(sphere["vertices"]))])
    assert torch.allclose(seen["z"], expected, atol=1e-6)  # vertex ids 0..V-1 come out sorted


def test_padding_does_not_change_a_meshs_outputs(box, sphere):
    model = warmed_up(collate_meshes([box, sphere]))
    n = len(box["faces"])
    alone = model(collate_meshes([box]))
    for batch, row in ((collate_meshes([box, sphere]), 0), (collate_meshes([sphere, box]), 1)):
        out = model(batch)
        assert torch.allclose(out["logits"][row, :n], alone["logits"][0], atol=1e-5)
        assert torch.equal(out["codes"][row, :n], alone["codes"][0])
        assert (out["codes"][row, n:] == -1).all()


def test_decode_codes_reproduces_the_forward_pass(box, sphere):
    batch = collate_meshes([box, sphere])
    model = warmed_up(batch)
    out = model(batch)
    codes, mask = model.encode(batch)
    assert torch.equal(codes, out["codes"])
    decoded = model.decode_codes(codes, mask)
    assert torch.allclose(decoded["logits"][mask], out["logits"][mask], atol=1e-5)
    assert torch.equal(decoded["coordinates"][mask], out["logits"][mask].argmax(-1))
    assert (decoded["coordinates"][~mask] == -1).all()
    targets = face_coordinates(batch["vertices"], batch["faces"], mask)[mask]
    exact = (decoded["coordinates"][mask] == targets).all(-1).float().mean()
    assert torch.isclose(out["triangle_accuracy"], exact)


# ------------------------------------------------------------------------------------------
# Training behaviour, checkpoints
# ------------------------------------------------------------------------------------------


def test_ema_moves_the_codebook_in_train_mode_only(box, sphere):
    batch = collate_meshes([box, sphere])
    model = tiny_model()
    model(batch)  # first batch: k-means initialisation, not yet an EMA step
    before = model.quantizer.codebook.clone()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for _ in range(3):
        out = model(batch)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
    assert not torch.equal(model.quantizer.codebook, before)
    buffers = dict(model.quantizer.named_buffers())
    assert torch.equal(buffers["rvq.layers.0._codebook.embed"][0], model.quantizer.codebook)  # EMA, not gradient
    assert not any("_codebook" in name for name, _ in model.named_parameters())

    model.eval()
    frozen = {k: v.clone() for k, v in model.state_dict().items()}
    with torch.no_grad():
        for _ in range(3):
            model(batch)
    assert all(torch.equal(v, frozen[k]) for k, v in model.state_dict().items())


def test_loss_decreases_over_a_few_steps(box, sphere):
    batch = collate_meshes([box, sphere])
    model = tiny_model()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(30):
        out = model(batch)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        losses.append(out["loss"].item())
    assert all(math.isfinite(x) for x in losses)
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5]), losses


def test_save_load_round_trip_is_exact(box, sphere, tmp_path):
    batch = collate_meshes([box, sphere])
    model = warmed_up(batch, steps=3)
    expected = model(batch)
    directory = model.save(tmp_path / "ckpt")

    meta = json.loads((directory / CONFIG_FILE).read_text())
    assert meta["version"] == 1 and AutoencoderConfig.from_dict(meta["config"]) == TINY
    with safe_open(str(directory / WEIGHTS_FILE), framework="pt") as f:  # a safetensors file
        assert any("codebook" in k for k in f.keys())  # noqa: SIM118 (safe_open is not iterable)

    loaded = MeshAutoencoder.load(directory)
    assert not loaded.training
    got = loaded(batch)
    for key in ("logits", "codes", "loss", "recon_loss", "commit_loss"):
        assert torch.equal(got[key], expected[key]), key
    assert torch.equal(loaded.quantizer.codebook, model.quantizer.codebook)


def test_load_refuses_other_versions(box, tmp_path):
    directory = tiny_model().save(tmp_path / "ckpt")
    meta = json.loads((directory / CONFIG_FILE).read_text())
    (directory / CONFIG_FILE).write_text(json.dumps({**meta, "version": 99}))
    with pytest.raises(ValueError, match="version 99"):
        MeshAutoencoder.load(directory)
