"""The tokenize stage, the tokenized reader, the torch adapter and the toolkit commands."""

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import copy_without_last_shard, fingerprint
from meshgpt_data.cli import app
from meshgpt_data.formats.decimated import DecimatedDataset
from meshgpt_data.formats.tokenized import TokenizedDataset
from meshgpt_data.mesh.quantize import dequantize, face_adjacency, order_mesh, quantize_mesh
from meshgpt_data.tokenize.stage import FINETUNE_SYNSETS, TokenizeConfig, TokenizeError, split_of, tokenize_dataset
from meshgpt_data.toolkit.verify import verify

runner = CliRunner()


def test_every_kept_model_is_tokenized_canonically(decimated, tokenized):
    dec = DecimatedDataset(decimated)
    tok = TokenizedDataset(tokenized)
    assert len(tok) == len(dec) and tok.model_ids == dec.ids  # same models, same (shard) order
    all_meshes = tok.filter(variant="all")
    assert len(all_meshes) == sum(len(m.variants) for m in dec)
    for model in dec:
        meshes = tok.variants(model.id)
        assert [m.variant for m in meshes] == ["selected"] + ["augmentation"] * (len(meshes) - 1)
        for stored, mesh in zip(model.variants, meshes):
            assert mesh.vertices.dtype == np.uint8 and mesh.vertices.max() < 128
            q, f = quantize_mesh(stored.vertices, stored.faces)
            assert np.array_equal(mesh.vertices, q) and np.array_equal(mesh.faces, f)
            assert np.array_equal(mesh.adjacency, face_adjacency(f))
            assert np.array_equal(mesh.float_vertices, stored.vertices)
            assert np.array_equal(mesh.float_faces, stored.faces)
            assert mesh.angle == stored.angle and mesh.hausdorff == stored.hausdorff
            ov, of = order_mesh(mesh.vertices, mesh.faces)
            assert np.array_equal(ov, mesh.vertices) and np.array_equal(of, mesh.faces)
            assert 0 < len(mesh.faces) <= 800


def test_splits_follow_the_id_hash(tokenized):
    tok = TokenizedDataset(tokenized, variant="all")
    config = TokenizeConfig()
    for mesh in tok:
        assert mesh.split == split_of(mesh.id, mesh.category, config)
        assert mesh.split in ("train", "test")  # the sample tree holds only fine-tuning categories


def test_split_rule_is_9_to_1_stable_and_pretrain_elsewhere():
    config = TokenizeConfig()
    ids = [f"03001627/{i:032x}" for i in range(20000)]
    splits = [split_of(i, "chair", config) for i in ids]
    assert 0.09 < splits.count("test") / len(ids) < 0.11
    # adding models never moves existing ones: the rule looks at one id only
    assert [split_of(i, "chair", config) for i in ids[:100]] == splits[:100]
    assert split_of("02691156/abc", "airplane", config) == "pretrain"
    assert split_of("03001627/abc", "whatever", config) != "pretrain"  # synset decides
    assert split_of("chairs/x", "chair", TokenizeConfig(finetune_categories=("chair",))) != "pretrain"
    other_seed = [split_of(i, "chair", TokenizeConfig(split_seed=1)) for i in ids[:2000]]
    assert other_seed != splits[:2000]
    assert set(FINETUNE_SYNSETS) == {"03001627", "04379243", "02828884", "03636649"}


def test_reader_access_and_filters(tokenized):
    tok = TokenizedDataset(tokenized)
    first = tok[0]
    assert tok[first.id].faces.tolist() == first.faces.tolist()
    assert tok[-1].id == tok.model_ids[-1]
    assert [m.id for m in tok] == tok.model_ids  # iteration in shard order
    train, test = tok.filter(split="train"), tok.filter(split="test")
    assert len(train) + len(test) == len(tok)
    assert all(m.split == "train" for m in train)
    chairs = tok.filter(category="chair")
    assert len(chairs) and all(m.category == "chair" for m in chairs)
    assert len(tok.filter(category="03001627")) == len(chairs)
    aug = tok.filter(variant="augmentation")
    assert all(m.variant == "augmentation" for m in aug)
    with pytest.raises(ValueError, match="unknown split"):
        tok.filter(split="validation")
    with pytest.raises(KeyError):
        tok["no/such"]


def test_rejections_and_dropped_variants(decimated, tmp_path):
    summary = tokenize_dataset(decimated, tmp_path / "tok", TokenizeConfig(max_faces=100))
    dec = DecimatedDataset(decimated)
    too_big = [m.id for m in dec if len(quantize_mesh(m.selected.vertices, m.selected.faces)[1]) > 100]
    assert too_big and sorted(r["id"] for r in summary.rejections) == sorted(too_big)
    assert all(r["reason"] == "too_many_faces" and r["detail"] for r in summary.rejections)
    tok = TokenizedDataset(tmp_path / "tok", variant="all")
    assert all(len(m.faces) <= 100 for m in tok)
    assert summary.models + summary.rejected == len(dec)


def test_resume_and_determinism(decimated, tokenized, tmp_path):
    out = tmp_path / "tok"
    copy_without_last_shard(tokenized, out)
    summary = tokenize_dataset(decimated, out)
    assert summary.resumed_shards == len(json.loads((tokenized / "index.json").read_text())["shards"]) - 1
    assert fingerprint(out) == fingerprint(tokenized)
    with pytest.raises(TokenizeError, match="levels differ"):
        tokenize_dataset(decimated, out, TokenizeConfig(levels=64))


def test_torch_adapter_and_collate(tokenized):
    torch = pytest.importorskip("torch")
    from meshgpt_model.train.data import MeshTokenDataset, collate_meshes

    ds = MeshTokenDataset(tokenized, split="train")
    batch = collate_meshes([ds[0], ds[1], ds[2]])
    counts = batch["face_counts"].tolist()
    assert batch["faces"].shape == (3, max(counts), 3)
    for b in range(3):
        item = ds[b]
        assert torch.equal(batch["faces"][b, : counts[b]], item["faces"])
        assert (batch["faces"][b, counts[b] :] == -1).all()
        assert batch["face_mask"][b].sum() == counts[b]
        n = batch["adjacency_counts"][b]
        assert torch.equal(batch["adjacency"][b, :n], item["adjacency"])
        assert (batch["adjacency"][b, n:] == -1).all()
    loader = torch.utils.data.DataLoader(ds, batch_size=4, collate_fn=collate_meshes)
    assert sum(len(b["index"]) for b in loader) == len(ds)


def test_online_augmentation(tokenized):
    pytest.importorskip("torch")
    from meshgpt_model.train.data import MeshTokenDataset

    ds = MeshTokenDataset(tokenized, augment=True, seed=1)
    a, b = ds[0], ds[0]
    assert all((a[k] == b[k]).all() for k in ("vertices", "faces"))  # reproducible
    ds.set_epoch(1)
    c = ds[0]
    assert c["vertices"].shape != a["vertices"].shape or not (c["vertices"] == a["vertices"]).all()
    for i in range(len(ds)):
        item = ds[i]
        v, f = item["vertices"].numpy(), item["faces"].numpy()
        assert v.max() < 128 and v.min() >= 0
        ov, of = order_mesh(v, f)
        assert np.array_equal(ov, v) and np.array_equal(of, f)
        assert np.array_equal(item["adjacency"].numpy(), face_adjacency(f))
        span = dequantize(v).max(0) - dequantize(v).min(0)
        assert span.max() == pytest.approx(1.0 - 1 / 128, abs=2 / 128)  # longest side still ~1


# -- toolkit --------------------------------------------------------------------------------------


def flat(output: str) -> str:
    return " ".join(output.replace("│", " ").split())


def test_verify_passes_on_both_formats(decimated, tokenized):
    for path in (decimated, tokenized):
        report = verify(path)
        assert report.ok, report.problems
        assert report.models > 0 and report.meshes >= report.models
    r = runner.invoke(app, ["verify", str(tokenized)])
    assert r.exit_code == 0 and "PASS" in r.output


@pytest.mark.parametrize("damage", ["truncate", "flip", "remove"])
def test_verify_names_the_damaged_shard(tokenized, tmp_path, damage):
    copy = tmp_path / "tok"
    shutil.copytree(tokenized, copy)
    shard = copy / "shards" / "shard-00001.zarr"
    chunk = shard / "faces" / "c" / "0" / "0"
    data = chunk.read_bytes()
    if damage == "truncate":
        chunk.write_bytes(data[: len(data) // 2])
    elif damage == "flip":
        chunk.write_bytes(data[:-1] + bytes([data[-1] ^ 0xFF]))
    else:
        shutil.rmtree(shard)
    report = verify(copy)
    assert not report.ok
    assert all("shard-00001" in p for p in report.problems), report.problems
    r = runner.invoke(app, ["verify", str(copy), "--json"])
    assert r.exit_code == 1 and json.loads(r.stdout)["ok"] is False


def test_verify_detects_broken_invariant(decimated, tmp_path):
    import zarr

    copy = tmp_path / "ds"
    shutil.copytree(decimated, copy)
    group = zarr.open_group(str(copy / "shards" / "shard-00000.zarr"), mode="r+")
    h = group["variant_hausdorff"][...]
    h[0] = 0.5
    group["variant_hausdorff"][...] = h
    problems = verify(copy).problems
    assert any("checksum" in p for p in problems) and any("Hausdorff" in p for p in problems)


def test_info_and_stats(decimated, tokenized, tmp_path):
    r = runner.invoke(app, ["info", str(tokenized), "--json"])
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)
    tok = TokenizedDataset(tokenized)
    assert report["models"] == len(tok) and report["format"] == "meshgpt-tokenized"
    assert sum(report["splits"].values()) == len(tok)
    assert sum(report["categories"].values()) == len(tok)
    assert report["selected_faces_quantiles"]["0.5"] == float(np.median([len(m.faces) for m in tok]))
    assert report["provenance"]["source_root"] and report["provenance"]["decimate_config"]["delta"] == 0.01
    r = runner.invoke(app, ["info", str(decimated)])
    assert r.exit_code == 0 and "meshgpt-decimated" in flat(r.output)
    for path in (decimated, tokenized):
        png = tmp_path / f"{path.name}.png"
        r = runner.invoke(app, ["stats", str(path), "--plot", str(png)])
        assert r.exit_code == 0, r.output
        from PIL import Image

        with Image.open(png) as im:
            assert im.size[0] > 600 and np.asarray(im.convert("L")).std() > 10


def test_export_formats(tokenized, tmp_path):
    tok = TokenizedDataset(tokenized)
    r = runner.invoke(app, ["export", str(tokenized), "--out", str(tmp_path / "npz"), "--format", "npz"])
    assert r.exit_code == 0, r.output
    for mesh in tok:
        synset, model_id = mesh.id.split("/")
        with np.load(tmp_path / "npz" / synset / f"{model_id}.npz") as z:
            assert z["vertices"].dtype == np.uint8
            assert np.array_equal(z["vertices"], mesh.vertices) and np.array_equal(z["faces"], mesh.faces)
    r = runner.invoke(app, ["export", str(tokenized), "--out", str(tmp_path / "ply"), "--format", "ply"])
    assert r.exit_code == 0, r.output
    import trimesh

    mesh = tok[0]
    synset, model_id = mesh.id.split("/")
    ply = trimesh.load(tmp_path / "ply" / synset / f"{model_id}.ply", process=False)
    assert np.allclose(ply.vertices, dequantize(mesh.vertices), atol=1e-6)
    assert np.array_equal(ply.faces, mesh.faces)
    r = runner.invoke(app, ["export", str(tokenized), "--out", str(tmp_path / "x"), "--format", "stl"])
    assert r.exit_code == 2


def test_tokenize_cli(decimated, tmp_path):
    r = runner.invoke(app, ["tokenize", str(decimated), "--out", str(tmp_path / "t"), "--json"])
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)
    assert report["models"] == len(DecimatedDataset(decimated)) and set(report["splits"]) == {"train", "test", "pretrain"}
    r = runner.invoke(app, ["tokenize", str(tmp_path / "t"), "--out", str(tmp_path / "t2")])
    assert r.exit_code == 2 and "expected 'meshgpt-decimated'" in flat(r.output)


def test_preview_grid(tokenized, decimated, tmp_path):
    from PIL import Image

    from meshgpt_data.blender.grid import grid_size

    ids = TokenizedDataset(tokenized).model_ids[:2]
    png = tmp_path / "preview.png"
    args = ["preview", str(tokenized), "--out", str(png), "--cell-size", "96"]
    r = runner.invoke(app, args + sum((["--ids", i] for i in ids), []))
    assert r.exit_code == 0, r.output
    with Image.open(png) as im:
        assert im.size == grid_size(2, 3, 96, titles=True)
        pixels = np.asarray(im.convert("L"))
    assert pixels.std() > 20  # meshes were drawn
    r = runner.invoke(app, ["preview", str(decimated), "--out", str(png), "--ids", "no/such"])
    assert r.exit_code == 2 and "no/such" in flat(r.output)
