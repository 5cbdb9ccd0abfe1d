"""The autoencoder as the paper trains it: the quantizer trains on the codes it chose, one-face
micro-batches, fp32 encoding, the face graph (edge or vertex), the paper's commitment loss.

Tiny preset, tiny meshes, CPU. Each test fails on the code before the fix it covers.
"""

import dataclasses

import numpy as np
import pytest
import torch
import trimesh

from meshgpt_model.nn.autoencoder import AutoencoderConfig, MeshAutoencoder
from meshgpt_model.train.data import collate_meshes
from train_helpers import trimesh_item as item

TINY = AutoencoderConfig.preset("tiny")


@pytest.fixture(scope="module")
def batch():
    meshes = [trimesh.creation.icosphere(subdivisions=2), trimesh.creation.box(extents=(1.0, 0.6, 0.8)),
              trimesh.creation.cylinder(radius=0.3, height=1.0, sections=24)]
    return collate_meshes([item(m, i) for i, m in enumerate(meshes)])


pytestmark = pytest.mark.usefixtures("one_thread")


def model_for(config: AutoencoderConfig = TINY, seed: int = 0) -> MeshAutoencoder:
    torch.manual_seed(seed)
    return MeshAutoencoder(config)


# -- bug 1: z_hat and L_commit from the vectors that were selected ---------------------------------


def test_decoder_sees_the_pre_update_vectors_of_the_returned_codes(batch):
    # A high dead-code threshold makes the call re-seed codes as well as move them by EMA;
    # straight-through, so that the decoder input is z_hat exactly (the rotation trick's is
    # z_hat up to rounding, checked at the end).
    config = dataclasses.replace(TINY, dead_code_threshold=0.5, gradient_estimator="straight-through")
    model = model_for(config).train()
    model(batch)  # k-means initialisation
    seen = {}
    model.decoder.register_forward_pre_hook(lambda m, args: seen.__setitem__("emb", args[0].detach().clone()))
    model.quantizer.register_forward_pre_hook(lambda m, args: seen.__setitem__("corners", args[0].detach().clone()))
    before = model.quantizer.codebook.detach().clone()  # (K, d)
    out = model(batch)
    after = model.quantizer.codebook.detach()
    assert not torch.equal(before, after)  # the call did update the codebook
    mask = batch["face_mask"]
    codes = out["codes"][mask].view(-1, 3, TINY.rq_depth)  # (N, 3, depth)
    n = codes.shape[0]
    expected = before[codes[..., 0]]
    for level in range(1, TINY.rq_depth):
        expected = expected + before[codes[..., level]]
    expected = expected.reshape(n, 3 * TINY.code_dim)
    assert torch.equal(seen["emb"][mask], expected)  # exactly, not within rounding
    # L_commit = sum over levels of mean || z - z_hat^(d) ||^2, z the mean corner feature per vertex.
    corners = seen["corners"].double().numpy()  # (N, 3, d)
    ids = (torch.arange(mask.shape[0])[:, None, None] * batch["vertices"].shape[1] + batch["faces"])[mask].numpy()
    uniq, inv = np.unique(ids.reshape(-1), return_inverse=True)
    z = np.zeros((len(uniq), TINY.code_dim))
    np.add.at(z, inv, corners.reshape(-1, TINY.code_dim))
    z /= np.bincount(inv)[:, None]
    vertex_codes = np.zeros((len(uniq), TINY.rq_depth), dtype=np.int64)
    vertex_codes[inv] = codes.reshape(-1, TINY.rq_depth).numpy()
    e = before.double().numpy()
    partial, commit = 0.0, 0.0
    for level in range(TINY.rq_depth):
        partial = partial + e[vertex_codes[:, level]]
        commit += ((z - partial) ** 2).mean()
    assert float(out["commit_loss"].detach()) == pytest.approx(commit, rel=1e-4)

    # The same with the tiny preset's rotation trick: the decoder input equals it within rounding.
    rotation = model_for(dataclasses.replace(config, gradient_estimator="rotation")).train()
    rotation.load_state_dict(model.state_dict())
    rotation.decoder.register_forward_pre_hook(lambda m, args: seen.__setitem__("rot", args[0].detach().clone()))
    before = rotation.quantizer.codebook.detach().clone()
    out = rotation(batch)
    codes = out["codes"][mask].view(-1, 3, TINY.rq_depth)
    expected = sum(before[codes[..., level]] for level in range(TINY.rq_depth)).reshape(n, 3 * TINY.code_dim)
    assert torch.allclose(seen["rot"][mask], expected, atol=1e-5)


def test_eval_mode_decodes_a_meshs_codes_like_decode_codes(batch):
    model = model_for().train()
    for _ in range(3):
        model(batch)
    model.eval()
    out = model(batch)
    again = model.decode_codes(out["codes"], batch["face_mask"])
    assert torch.allclose(out["logits"], again["logits"], atol=1e-5)


# -- bug 3: a micro-batch of one face ------------------------------------------------------------------


def test_a_one_face_training_batch_trains_with_a_clear_warning():
    one = {"vertices": torch.tensor([[0, 0, 0], [100, 0, 0], [0, 90, 10]]), "faces": torch.tensor([[0, 1, 2]]),
           "adjacency": torch.zeros((0, 2), dtype=torch.long), "index": 0}
    model = model_for().train()
    with pytest.warns(UserWarning, match="single face"):
        out = model(collate_meshes([one]))
    out["loss"].backward()
    assert torch.isfinite(out["loss"])
    assert model.encoder.convs[0].lin_r.weight.grad.abs().sum() > 0
    running = model.encoder.norms[0].running_mean.clone()
    with pytest.warns(UserWarning):
        model(collate_meshes([one]))
    assert torch.equal(model.encoder.norms[0].running_mean, running)  # one face leaves the statistics alone


# -- bug 5: codes are fp32 codes, even under autocast ----------------------------------------------


def test_encode_under_bf16_autocast_gives_the_fp32_codes(batch):
    model = model_for().train()
    for _ in range(3):
        model(batch)
    model.eval()
    codes, mask = model.encode(batch)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        codes_bf16, _ = model.encode(batch)
    assert torch.equal(codes, codes_bf16)


# -- departure 6: face graph by edge or by vertex -----------------------------------------------------


def test_vertex_face_graph_matches_trimesh_face_neighborhood():
    from meshgpt_model.nn.encoder import batch_vertex_face_graph, vertex_face_pairs

    sphere = trimesh.creation.icosphere(subdivisions=1)  # 80 faces
    pairs = vertex_face_pairs(torch.from_numpy(sphere.faces.astype(np.int64)))
    reference = np.unique(np.sort(trimesh.graph.face_neighborhood(sphere), 1), axis=0)
    assert len(sphere.face_adjacency) == 120 and len(pairs) == 450
    assert np.array_equal(pairs.numpy(), reference)
    # Two padded meshes: each keeps its own pairs, the second shifted by the first's face count.
    box = trimesh.creation.box()
    b = collate_meshes([item(box), item(sphere)])
    edge_index = batch_vertex_face_graph(b["face_mask"], b["faces"])
    got = {tuple(e) for e in edge_index.T.tolist()}
    want = set()
    for offset, f in ((0, b["faces"][0][b["face_mask"][0]]), (12, b["faces"][1][b["face_mask"][1]])):
        m = trimesh.Trimesh(np.zeros((int(f.max()) + 1, 3)), f.numpy(), process=False)
        for x, y in trimesh.graph.face_neighborhood(m):
            want.add((int(x) + offset, int(y) + offset))
    assert got == want


def test_face_graph_option_changes_the_encoder_graph(batch):
    edge = model_for().eval()
    vertex = model_for(dataclasses.replace(TINY, face_graph="vertex")).eval()
    vertex.load_state_dict(edge.state_dict())
    z_edge, z_vertex = edge.encode_faces(batch), vertex.encode_faces(batch)
    assert z_edge.shape == z_vertex.shape and not torch.allclose(z_edge, z_vertex)
    assert AutoencoderConfig.from_dict(vertex.config.to_dict()).face_graph == "vertex"
    with pytest.raises(ValueError, match="face_graph"):
        AutoencoderConfig(face_graph="corner")


# -- departure 7: the paper's commitment loss ------------------------------------------------------


def test_commitment_is_the_papers_sum_over_levels_weight_one(batch):
    assert AutoencoderConfig().commitment_weight == 1.0 and AutoencoderConfig().commitment_reduction == "sum"
    model = model_for().train()
    model(batch)
    model.eval()
    out = model(batch)
    assert torch.allclose(out["loss"], out["recon_loss"] + out["commit_loss"])
    mean_model = model_for(dataclasses.replace(TINY, commitment_reduction="mean")).eval()
    mean_model.load_state_dict(model.state_dict())
    assert torch.allclose(mean_model(batch)["commit_loss"], out["commit_loss"] / TINY.rq_depth)


# -- the CLI carries the new choices ------------------------------------------------------------------


def test_train_autoencoder_cli_takes_face_graph_commitment_and_schedule(tokenized, tmp_path):
    import json

    from typer.testing import CliRunner

    from meshgpt_model.cli import app
    from meshgpt_model.train.config import TrainConfig
    from meshgpt_model.train.optim import lr_factor

    runner = CliRunner()
    out = tmp_path / "ae"
    args = ["train", "autoencoder", "--data", str(tokenized), "--out", str(out), "--preset", "tiny", "--max-steps", "4",
            "--batch-size", "2", "--grad-accum", "1", "--device", "cpu", "--log-every", "1", "--lr", "1e-3",
            "--face-graph", "vertex", "--commitment-reduction", "mean", "--commitment-weight", "0.5",
            "--gradient-estimator", "rotation", "--schedule", "cosine", "--warmup-steps", "2", "--min-lr", "1e-4", "--weight-decay", "0.05"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    config = json.loads((out / "checkpoint" / "config.json").read_text())["config"]
    assert (config["face_graph"], config["commitment_reduction"], config["commitment_weight"]) == ("vertex", "mean", 0.5)
    assert config["gradient_estimator"] == "rotation"
    train = TrainConfig.from_dict(json.loads((out / "train_config.json").read_text()))
    assert (train.schedule, train.warmup_steps, train.min_lr, train.weight_decay) == ("cosine", 2, 1e-4, 0.05)
    lrs = [float(row.split(",")[1]) for row in (out / "metrics.csv").read_text().splitlines()[1:]]
    assert lrs == pytest.approx([1e-3 * lr_factor(s, train) for s in range(1, 5)])
    bad = runner.invoke(app, [*args[:5], str(tmp_path / "x"), "--face-graph", "corner"])
    assert bad.exit_code == 2 and "'--face-graph'" in bad.output and "'corner' is not one of 'edge', 'vertex'" in bad.output
    bad = runner.invoke(app, [*args[:5], str(tmp_path / "y"), "--gradient-estimator", "gumbel"])
    assert bad.exit_code == 2 and "'--gradient-estimator'" in bad.output and "'gumbel' is not one of 'straight-through', 'rotation'" in bad.output


# -- the gradient estimator: straight-through (the paper) or the rotation trick --------------------


def test_rotation_trick_decodes_z_hat_and_rotates_the_gradient(batch):
    """Both estimators give the decoder the selected codes' sum; straight-through hands the
    encoder the decoder's gradient unchanged, the rotation trick hands it R^T g |z_hat| / |z|,
    with R the rotation taking z's direction to z_hat's (checked against an explicit matrix)."""
    from meshgpt_model.nn.quantizer import VertexResidualQuantizer

    torch.manual_seed(0)
    corners = torch.randn(6, 3, 8, dtype=torch.float64).float()
    ids = torch.arange(18).reshape(6, 3)  # every corner its own vertex: z is the corner feature
    outputs = {}
    for estimator in ("straight-through", "rotation"):
        torch.manual_seed(1)
        q = VertexResidualQuantizer(dim=8, codebook_size=16, depth=2, ema_decay=0.99, sample_temperature=0.0,
                                    kmeans_init=True, kmeans_iters=5, dead_code_threshold=0.0,
                                    gradient_estimator=estimator).train()
        z = corners.clone().requires_grad_(True)
        codebook = q._codebook_at_selection(z.detach().reshape(-1, 8))
        quantized, codes, _ = q(z, ids)
        z_hat = (codebook[codes[..., 0]] + codebook[codes[..., 1]])
        upstream = torch.randn_like(quantized)
        (quantized * upstream).sum().backward()
        outputs[estimator] = (quantized.detach(), z_hat, z.grad.clone(), upstream)
    st, rot = outputs["straight-through"], outputs["rotation"]
    assert torch.equal(st[0], st[1])  # exactly z_hat
    assert torch.allclose(rot[0], rot[1], atol=1e-5)  # z_hat up to rounding
    assert torch.equal(st[2], st[3])  # straight-through: the decoder's gradient itself
    # Rotation trick: d quantized / d z = (|z_hat| / |z|) R with R u = v (u, v unit z, z_hat),
    # R = I - 2 w w^T + 2 v u^T, w = (u + v) / |u + v|; the gradient is its transpose applied to g.
    z, zh, g = corners.double().reshape(-1, 8), rot[1].double().reshape(-1, 8), rot[3].double().reshape(-1, 8)
    for i in range(len(z)):
        u, v = z[i] / z[i].norm(), zh[i] / zh[i].norm()
        w = (u + v) / (u + v).norm()
        r = torch.eye(8, dtype=torch.float64) - 2 * torch.outer(w, w) + 2 * torch.outer(v, u)
        assert torch.allclose(r @ u, v, atol=1e-9)
        expected = (zh[i].norm() / z[i].norm()) * (r.T @ g[i])
        assert torch.allclose(rot[2].double().reshape(-1, 8)[i], expected, atol=1e-4)
    assert not torch.allclose(rot[2], st[2], atol=1e-3)
    # Eval mode returns z_hat itself with either estimator.
    q.eval()
    quantized, codes, _ = q(corners, ids)
    assert torch.equal(quantized, q.lookup(codes))
    with pytest.raises(ValueError, match="gradient_estimator"):
        AutoencoderConfig(gradient_estimator="gumbel")


# -- every RQ level decodes the vector it selected -------------------------------------------------


def library_output(quantizer):
    """Record the first value ResidualVQ returns (its quantized output, which the library builds
    from each level's vectors as they were when that level selected)."""
    seen = []
    original = quantizer.rvq.forward

    def forward(*args, **kwargs):
        out = original(*args, **kwargs)
        seen.append(out[0].detach().clone())
        return out

    quantizer.rvq.forward = forward
    return seen


@pytest.mark.parametrize("depth", [2, 3])
def test_every_level_decodes_what_the_library_selected_with_dead_codes_and_kmeans(depth):
    # Train mode with k-means initialisation and dead-code re-seeding on, data drifting from step
    # to step (so codes die and are re-seeded between the levels' selections in the library).
    from meshgpt_model.nn.quantizer import VertexResidualQuantizer

    torch.manual_seed(0)
    q = VertexResidualQuantizer(32, 512, depth, 0.99, 0.1, True, 10, 0.1).train()
    seen = library_output(q)
    vertices = 600
    ids = torch.arange(vertices).repeat_interleave(3).reshape(-1, 3)  # 3 corners of each vertex
    reseeded = 0
    for step in range(6):
        before = q.codebook.detach().clone()
        x = torch.randn(vertices, 32) * (1 + step) + 0.5 * step
        out, codes, _ = q(x[:, None, :].expand(-1, 3, -1).contiguous(), ids)
        ours, theirs = out[:, 0].detach(), seen[-1][0]  # (V, dim)
        rel = (ours - theirs).norm(dim=1) / theirs.norm(dim=1).clamp_min(1e-12)
        assert rel.max() < 1e-5, f"step {step}: {(rel > 0.01).float().mean():.1%} of vertices decode another vector"
        if step:
            reseeded += int((q.codebook.detach() - before).norm(dim=1).gt(1e-3).sum())
    assert reseeded > 100  # the check ran with codes being re-seeded
    # Eval mode leaves the re-seeding setting as it was.
    assert q.rvq.layers[0]._codebook.has_dead_code_replacement
    q.eval()
    q(x[:, None, :].expand(-1, 3, -1).contiguous(), ids)
    assert q.rvq.layers[0]._codebook.has_dead_code_replacement


# -- k-means initialisation from enough vectors ------------------------------------------------------


def test_kmeans_initialises_the_codebook_from_several_batches_before_the_first_step(batch, tokenized, tmp_path):
    # One micro-batch holds far fewer vertices than the codebook has codes: the library then
    # initialised most codes as duplicates of a few hundred vectors.
    config = dataclasses.replace(TINY, codebook_size=256, kmeans_init_vectors=500)
    model = model_for(config).train()
    norms = {k: v.clone() for k, v in model.state_dict().items() if "running" in k or "num_batches" in k}
    rng = np.random.default_rng(0)
    batches = []
    for i in range(20):  # different boxes and cylinders: different vertices in every batch
        meshes = [trimesh.creation.box(extents=rng.uniform(0.2, 1.0, 3)),
                  trimesh.creation.cylinder(radius=rng.uniform(0.1, 0.4), height=rng.uniform(0.3, 1.0), sections=12)]
        batches.append(collate_meshes([item(m, j) for j, m in enumerate(meshes)]))
    assert int(batches[0]["vertex_counts"].sum()) < 256  # one batch alone could not fill the codebook
    used = model.initialise_codebook(batches)
    assert used == 500 and bool(model.quantizer.rvq.layers[0]._codebook.initted)
    codebook = model.quantizer.codebook
    distinct = len(torch.unique(codebook.round(decimals=5), dim=0))
    assert distinct == 256  # no duplicated codes
    for k, v in model.state_dict().items():  # the pass leaves the batch norms as they were
        if k in norms:
            assert torch.equal(v, norms[k]), k
    assert model.initialise_codebook([batch]) == 0  # once only
    # The training run does it before its first step, and a resumed run does not do it again.
    from meshgpt_model.train.autoencoder_run import train_autoencoder
    from meshgpt_model.train.config import train_config

    cfg = train_config("autoencoder", "tiny", max_steps=2, device="cpu", batch_size=2, log_every=1)
    options = {"codebook_size": 64, "kmeans_init_vectors": 300}
    trainer = train_autoencoder(tokenized, tmp_path / "ae", "tiny", cfg, progress=False, evaluate=False,
                                model_options=options)
    assert bool(trainer.model.quantizer.rvq.layers[0]._codebook.initted)
    import meshgpt_model.nn.autoencoder as ae_module

    calls = []
    original = ae_module.MeshAutoencoder.initialise_codebook
    ae_module.MeshAutoencoder.initialise_codebook = lambda self, b: calls.append(original(self, b)) or calls[-1]
    try:
        more = train_config("autoencoder", "tiny", max_steps=3, device="cpu", batch_size=2, log_every=1)
        train_autoencoder(tokenized, tmp_path / "ae", "tiny", more, progress=False, evaluate=False, resume=True,
                          model_options=options)
    finally:
        ae_module.MeshAutoencoder.initialise_codebook = original
    assert calls == []  # resumed at step 2: the codebook came from the checkpoint
