"""OBJ files as real exporters write them: concave polygons, tabs and indentation, index 0,
binary garbage without NUL bytes; through the reader and through the decimate CLI."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from meshgpt_data.cli import app
from meshgpt_data.formats.decimated import DecimatedDataset
from meshgpt_data.mesh.geometry import GeometryError
from meshgpt_data.mesh.reading import polygon_is_convex, read_mesh

runner = CliRunner()

#: An L-shaped cap: area 3 * 1 + 1 * 2 = 5, concave at (1, 1).
L_CAP = [(0, 0), (3, 0), (3, 1), (1, 1), (1, 3), (0, 3)]


def l_prism(height: float = 1.0) -> str:
    """A closed L-shaped prism, outward winding, caps as single 6-gons (surface area 10 + 12 h)."""
    n = len(L_CAP)
    lines = [f"v {x} {y} 0" for x, y in L_CAP] + [f"v {x} {y} {height}" for x, y in L_CAP]
    lines.append("f " + " ".join(str(i + 1) for i in reversed(range(n))))  # bottom, facing -z
    lines.append("f " + " ".join(str(i + 1 + n) for i in range(n)))  # top, facing +z
    for i in range(n):
        j = (i + 1) % n
        lines.append(f"f {i + 1} {j + 1} {j + 1 + n} {i + 1 + n}")
    return "\n".join(lines) + "\n"


def areas_and_volume(v, f):
    t = v[f]
    cross = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    volume = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6
    return np.linalg.norm(cross, axis=1) / 2, cross, volume


def test_concave_ngons_are_ear_clipped(tmp_path):
    (tmp_path / "l.obj").write_text(l_prism())
    v, f = read_mesh(tmp_path / "l.obj")
    area, cross, volume = areas_and_volume(v, f)
    caps = np.abs(cross[:, 2]) > 0
    assert caps.sum() == 2 * (len(L_CAP) - 2)  # each 6-gon gives 4 triangles
    assert area[caps].sum() == pytest.approx(10.0)  # a fan from the first corner gives more
    assert area.sum() == pytest.approx(10.0 + 12.0)
    assert volume == pytest.approx(5.0)  # closed, every triangle wound outward
    top = cross[:, 2] > 0
    assert top.sum() == 4 and (cross[caps, 2] != 0).all()


def test_convexity_test():
    square = np.array([[[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]], float)
    dart = np.array([[[0, 0, 0], [2, 1, 0], [0, 2, 0], [0.5, 1, 0]]], float)
    flat = np.zeros((1, 4, 3))
    assert polygon_is_convex(np.concatenate([square, dart, flat])).tolist() == [True, False, True]


def test_tabs_indentation_and_crlf(tmp_path):
    text = "# tabbed\r\nv\t0 0 0\r\n  v 1 0 0\r\n\tv 0 1 0\r\nv  0 0  1\r\n  f\t1 3 2\r\n f 1 2 4\r\nf 1 4 3\r\nf 2 3 4\r\n"
    (tmp_path / "t.obj").write_text(text)
    v, f = read_mesh(tmp_path / "t.obj")
    assert v.shape == (4, 3) and f.shape == (4, 3)


def test_index_zero_is_invalid_geometry(tmp_path):
    (tmp_path / "z.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 0 1 2\n")
    with pytest.raises(GeometryError) as e:
        read_mesh(tmp_path / "z.obj")
    assert e.value.reason == "invalid_geometry" and "line 5" in e.value.detail and "index 0" in e.value.detail
    (tmp_path / "ok.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1/10 2/20 3/30\n")
    assert read_mesh(tmp_path / "ok.obj")[1].shape == (1, 3)  # "10", "20" are not index 0


def test_binary_garbage_without_nul_is_unreadable_and_fingerprinted(tmp_path):
    garbage = np.random.default_rng(1).integers(1, 256, 8192, dtype=np.uint8).tobytes()
    (tmp_path / "g.obj").write_bytes(garbage)
    fingerprint = {}
    with pytest.raises(GeometryError) as e:
        read_mesh(tmp_path / "g.obj", fingerprint=fingerprint)
    assert e.value.reason == "unreadable" and "binary" in e.value.detail
    import hashlib

    assert fingerprint["size"] == 8192 and fingerprint["sha256"] == hashlib.sha256(garbage).hexdigest()
    (tmp_path / "text.obj").write_text("this is not a mesh\n" * 20)
    with pytest.raises(GeometryError) as e:
        read_mesh(tmp_path / "text.obj")
    assert e.value.reason == "empty"


def test_cli_reads_what_exporters_write(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "lprism.obj").write_text(l_prism())
    (src / "tabs.obj").write_text(l_prism().replace("v ", "v\t").replace("\nf ", "\n  f "))
    (src / "zero.obj").write_text(l_prism() + "f 0 1 2\n")
    (src / "garbage.obj").write_bytes(np.random.default_rng(2).integers(1, 256, 4096, dtype=np.uint8).tobytes())
    out = tmp_path / "ds"
    r = runner.invoke(app, ["decimate", str(src), "--out", str(out), "--up-axis", "z", "--angles", "1,30",
                            "--hausdorff-samples", "200", "--workers", "1", "--no-progress", "--json"])
    assert r.exit_code == 0, r.output
    reasons = {x["id"]: x["reason"] for x in json.loads(r.stdout)["rejections"]}
    assert reasons == {"zero": "invalid_geometry", "garbage": "unreadable"}
    ds = DecimatedDataset(out)
    a, b = ds["lprism"], ds["tabs"]
    assert a.source_faces == b.source_faces == 2 * 4 + 6 * 2
    for model in (a, b):
        original = next(x for x in model.variants if x.angle == 0)  # always stored (distance 0)
        area, _, volume = areas_and_volume(original.vertices.astype(float), original.faces)
        # canonical frame: longest side 3 -> 1, so areas scale by 1/9 and volume by 1/27
        assert area.sum() == pytest.approx(22.0 / 9, rel=1e-5) and volume == pytest.approx(5.0 / 27, rel=1e-5)
