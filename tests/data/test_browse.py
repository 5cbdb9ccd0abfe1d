"""meshgpt-data browse: the catalog, filters and paging, the pages and the mesh endpoint (Flask's
test client; the real browser is in test_browser.py)."""

import re

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

pytest.importorskip("flask")

from meshgpt_data.cli import app as data_cli  # noqa: E402
from meshgpt_data.formats.decimated import DecimatedDataset  # noqa: E402
from meshgpt_data.formats.tokenized import TokenizedDataset  # noqa: E402
from meshgpt_data.mesh.quantize import dequantize  # noqa: E402
from meshgpt_data.toolkit.browse import create_app, decode_mesh, encode_mesh, open_source  # noqa: E402
from meshgpt_data.toolkit.browse.catalog import Catalog  # noqa: E402


@pytest.fixture(scope="module")
def tokenized_client(tokenized):
    source = open_source(tokenized)
    return source, create_app(source).test_client()


def test_wire_format_round_trip():
    rng = np.random.default_rng(0)
    v = rng.random((7, 3)).astype(np.float32)
    f = rng.integers(0, 7, (5, 3)).astype(np.int32)
    data = encode_mesh(v, f)
    assert len(data) == 8 + 7 * 12 + 5 * 12
    v2, f2 = decode_mesh(data)
    assert np.array_equal(v, v2) and np.array_equal(f, f2)


def test_tokenized_catalog_matches_reader(tokenized):
    catalog = open_source(tokenized).catalog
    ds = TokenizedDataset(tokenized)
    assert catalog.ids == [m.id for m in ds]
    for i, mesh in enumerate(ds):
        assert catalog.faces[i] == len(mesh.faces) and catalog.vertices[i] == len(mesh.vertices)
        assert catalog.splits[i] == mesh.split and catalog.angle[i] == pytest.approx(mesh.angle)
        assert catalog.variants[i] == len(ds.variants(mesh.id))


def test_decimated_catalog_matches_reader(decimated):
    catalog = open_source(decimated).catalog
    ds = DecimatedDataset(decimated)
    assert catalog.ids == ds.ids
    for i, model in enumerate(ds):
        assert catalog.faces[i] == len(model.selected.faces)
        assert catalog.angle[i] == pytest.approx(model.selected.angle)
        assert catalog.hausdorff[i] == pytest.approx(model.selected.hausdorff)
        assert catalog.variants[i] == len(model.variants)


def test_filters_match_brute_force():
    rng = np.random.default_rng(1)
    n = 2000
    cats = [["chair", "table", "lamp"][k] for k in rng.integers(0, 3, n)]
    splits = [["train", "test"][k] for k in rng.integers(0, 2, n)]
    faces = rng.integers(4, 800, n)
    angle = rng.integers(1, 61, n).astype(float)
    c = Catalog([f"m{i}" for i in range(n)], cats, splits, faces, faces // 2, angle, rng.random(n) * 0.01, np.ones(n, np.int64))
    got = c.select(category="table", split="test", min_faces=100, max_faces=500, min_angle=10, max_angle=30)
    want = [i for i in range(n) if cats[i] == "table" and splits[i] == "test" and 100 <= faces[i] <= 500 and 10 <= angle[i] <= 30]
    assert got.tolist() == want and len(want) > 10
    assert len(c.select(category="sofa")) == 0
    assert c.select().tolist() == list(range(n))


def test_list_page_filters_and_paging(tokenized_client):
    source, client = tokenized_client
    cat = source.catalog
    page = client.get("/?per_page=3")
    assert page.status_code == 200
    text = page.get_data(as_text=True)
    assert f"{len(cat)} of {len(cat)} models match" in text
    assert text.count('class="model-link"') == 3 and 'id="next"' in text
    # walking the pages lists every model once
    seen = []
    for p in range(1, -(-len(cat) // 3) + 1):
        seen += re.findall(r'href="/model/(\d+)"', client.get(f"/?per_page=3&page={p}").get_data(as_text=True))
    assert sorted(map(int, seen)) == list(range(len(cat)))
    category = cat.categories[0]
    lo = int(np.median(cat.faces))
    text = client.get(f"/?category={category}&min_faces={lo}&per_page=500").get_data(as_text=True)
    want = [i for i in range(len(cat)) if cat.categories[i] == category and cat.faces[i] >= lo]
    assert sorted(map(int, re.findall(r'href="/model/(\d+)"', text))) == want


@pytest.mark.parametrize(
    "url, code",
    [
        ("/?min_faces=abc", 400), ("/?per_page=0", 400), ("/?per_page=100000", 400), ("/?min_angle=nan", 400),
        ("/?category=nope", 400), ("/?split=nope", 400), ("/model/99999", 404), ("/model/-1", 404),
        ("/model/0?variant=999", 400), ("/mesh/0/nope.bin", 404), ("/mesh/99999/quantized.bin", 404),
        ("/static/../app.py", 404), ("/nothing", 404),
    ],
)
def test_bad_requests_get_short_error_pages(tokenized_client, url, code):
    _, client = tokenized_client
    response = client.get(url)
    assert response.status_code == code
    text = response.get_data(as_text=True)
    assert "Traceback" not in text and "File \"" not in text and len(text) < 1000


def test_model_page_and_meshes_come_from_the_shards(tokenized_client, tokenized):
    source, client = tokenized_client
    ds = TokenizedDataset(tokenized)
    row = int(np.argmax(source.catalog.variants))  # a model with augmentation variants
    mesh = ds[source.catalog.ids[row]]
    page = client.get(f"/model/{row}").get_data(as_text=True)
    assert mesh.id in page and 'id="wireframe"' in page
    for kind in ("original", "decimated", "quantized"):
        assert f"/mesh/{row}/{kind}.bin" in page
    v, f = decode_mesh(client.get(f"/mesh/{row}/quantized.bin").data)
    assert np.array_equal(f, mesh.faces) and np.allclose(v, dequantize(mesh.vertices, ds.levels))
    v, f = decode_mesh(client.get(f"/mesh/{row}/decimated.bin").data)
    assert np.array_equal(v, mesh.float_vertices) and np.array_equal(f, mesh.float_faces)
    # the original, read again from the source tree, is a closed surface like the source file
    v, f = decode_mesh(client.get(f"/mesh/{row}/original.bin").data)
    original = trimesh.Trimesh(v, f, process=False)
    assert len(f) > len(mesh.faces) and np.ptp(original.bounds, axis=0).max() == pytest.approx(1.0, abs=1e-5)
    # an augmentation variant
    variants = ds.variants(mesh.id)
    assert len(variants) > 1
    v, f = decode_mesh(client.get(f"/mesh/{row}/quantized.bin?variant=1").data)
    assert np.array_equal(f, variants[1].faces)
    page = client.get(f"/model/{row}?variant=1").get_data(as_text=True)
    assert page.count("augmentation") >= 2
    # the rejection list covers both stages: the decimate stage's rejections are there too
    text = client.get("/rejections").get_data(as_text=True)
    decimate_rejections = DecimatedDataset(ds.index["source"]).rejections
    assert f"Rejected models: {len(ds.rejections) + len(decimate_rejections)}" in text
    for r in decimate_rejections:
        assert r["id"] in text


def test_decimated_model_page(decimated):
    source = open_source(decimated)
    client = create_app(source).test_client()
    ds = DecimatedDataset(decimated)
    model = ds[0]
    v, f = decode_mesh(client.get("/mesh/0/decimated.bin").data)
    assert np.array_equal(v, model.selected.vertices) and np.array_equal(f, model.selected.faces)
    assert client.get("/model/0").status_code == 200
    text = client.get("/rejections").get_data(as_text=True)
    assert f"Rejected models: {len(ds.rejections)}" in text
    for r in ds.rejections:
        assert r["id"] in text and r["reason"] in text


def test_folder_source_with_manifest_and_a_bad_file(tmp_path):
    folder = tmp_path / "samples"
    (folder / "chair").mkdir(parents=True)
    box = trimesh.creation.box()
    box.export(folder / "chair" / "a.obj")
    trimesh.creation.icosphere(1).export(folder / "b.obj")
    (folder / "broken.obj").write_text("this is not a mesh\n")
    (folder / "chair" / "manifest.jsonl").write_text('{"file": "a.obj", "faces": 12, "vertices": 8}\n')
    source = open_source(folder)
    assert source.catalog.ids == ["b.obj", "chair/a.obj"]
    assert source.catalog.categories == ["", "chair"] and source.catalog.faces.tolist() == [80, 12]
    assert [r["id"] for r in source.rejections] == ["broken.obj"]
    client = create_app(source).test_client()
    v, f = decode_mesh(client.get("/mesh/1/sample.bin").data)
    assert trimesh.Trimesh(v, f).volume == pytest.approx(box.volume)
    text = client.get("/rejections").get_data(as_text=True)
    assert "broken.obj" in text and source.rejections[0]["reason"] in text
    assert "chosen angle" not in client.get("/").get_data(as_text=True)
    assert len(re.findall(r'href="/model/', client.get("/?category=chair").get_data(as_text=True))) == 1


def test_browse_cli(tokenized, tmp_path, monkeypatch):
    import meshgpt_data.toolkit.browse as browse

    calls = {}
    monkeypatch.setattr(browse, "serve", lambda app, host, port, announce: calls.update(app=app, host=host, port=port))
    result = CliRunner().invoke(data_cli, ["browse", str(tokenized), "--port", "9123"])
    assert result.exit_code == 0, result.output
    assert calls["host"] == "127.0.0.1" and calls["port"] == 9123
    assert calls["app"].test_client().get("/").status_code == 200
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "index.json").write_text('{"format": "meshgpt-decimated", "version": 99}')
    result = CliRunner().invoke(data_cli, ["browse", str(bad)])
    assert result.exit_code == 2 and "version 99" in result.output and "Traceback" not in result.output


def test_browse_cli_port_taken(tokenized):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = CliRunner().invoke(data_cli, ["browse", str(tokenized), "--port", str(port)])
    assert result.exit_code != 0 and "in use" in result.output and "Traceback" not in result.output
