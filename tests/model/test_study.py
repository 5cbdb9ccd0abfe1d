"""meshgpt-model study: create, the web app's rules (Flask's test client), votes surviving a kill,
concurrent participants, the report (Wilson interval checked against scipy)."""

import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

pytest.importorskip("flask")

from meshgpt_data.toolkit.browse import decode_mesh  # noqa: E402
from meshgpt_model.cli import app as model_cli  # noqa: E402
from meshgpt_model.evaluate.study import StudyError, create_study, report_table, study_report, wilson_interval  # noqa: E402
from meshgpt_model.evaluate.study.server import create_study_app  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def write_method(folder: Path, shapes: list[trimesh.Trimesh]) -> Path:
    folder.mkdir(parents=True)
    for i, mesh in enumerate(shapes):
        mesh.export(folder / f"sample-{i:04d}.obj")
    return folder


@pytest.fixture(scope="module")
def methods(tmp_path_factory):
    root = tmp_path_factory.mktemp("study")
    a = write_method(root / "ours", [trimesh.creation.box(extents=(1, 0.5 + 0.1 * i, 0.3)) for i in range(6)])
    b = write_method(root / "baseline", [trimesh.creation.icosphere(1, radius=0.5 + 0.05 * i) for i in range(5)])
    (b / "broken.obj").write_text("not a mesh\n")
    return a, b


def new_study(methods, tmp_path, name="s.sqlite", **kw) -> Path:
    out = tmp_path / name
    create_study(*methods, out, **kw)
    return out


def pairs_of(study: Path) -> list[tuple]:
    con = sqlite3.connect(study)
    try:
        return con.execute(
            "SELECT p.id, ma.name, mb.name, p.a_left, p.questions FROM pairs p "
            "JOIN meshes ma ON ma.id = p.a_mesh JOIN meshes mb ON mb.id = p.b_mesh ORDER BY p.id"
        ).fetchall()
    finally:
        con.close()


def test_wilson_interval_matches_scipy():
    from scipy.stats import binomtest

    for k, n in [(0, 10), (3, 10), (49, 98), (667, 784), (10, 10)]:
        ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        assert wilson_interval(k, n) == pytest.approx((ci.low, ci.high), abs=1e-9)
    assert all(np.isnan(wilson_interval(0, 0)))


def test_create_is_seeded_and_random_per_pair(methods, tmp_path):
    first = new_study(methods, tmp_path, "1.sqlite", pairs=12, seed=3)
    again = new_study(methods, tmp_path, "2.sqlite", pairs=12, seed=3)
    other = new_study(methods, tmp_path, "3.sqlite", pairs=12, seed=4)
    assert pairs_of(first) == pairs_of(again) != pairs_of(other)
    rows = pairs_of(first)
    assert len(rows) == 12 and {r[3] for r in rows} == {0, 1}  # A shown on both sides
    assert all(r[1].startswith("sample-") and r[2].startswith("sample-") for r in rows)
    # the first 6 draws of A use each of its 6 meshes once
    assert {r[0] for r in rows} == set(range(1, 13))
    meta = study_report(first)
    assert meta["pairs"] == 12 and meta["votes"] == 0
    con = sqlite3.connect(first)
    skipped = json.loads(con.execute("SELECT value FROM meta WHERE key = 'skipped'").fetchone()[0])
    assets = [r[0] for r in con.execute("SELECT asset FROM meshes")]
    con.close()
    assert [s["name"] for s in skipped] == ["broken.obj"] and skipped[0]["reason"]
    files = sorted(p.name for p in (tmp_path / "1.sqlite.files").iterdir())
    assert files == sorted(f"{a}.bin" for a in assets)
    assert all(re.fullmatch(r"[0-9a-f]{16}\.bin", f) for f in files)
    # split questions: half the pairs each
    split = new_study(methods, tmp_path, "4.sqlite", pairs=6, questions="split")
    assert sorted(r[4] for r in pairs_of(split)) == ["shape"] * 3 + ["triangulation"] * 3


def test_create_errors(methods, tmp_path):
    out = new_study(methods, tmp_path, pairs=2)
    with pytest.raises(StudyError, match="exists"):
        create_study(*methods, out)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(StudyError, match="no mesh files"):
        create_study(methods[0], empty, tmp_path / "x.sqlite")
    assert not (tmp_path / "x.sqlite").exists()
    with pytest.raises(StudyError, match="not a study"):
        study_report(tmp_path / "missing.sqlite")


def vote_form(page: str) -> dict:
    csrf = re.search(r'name="csrf" value="([^"]+)"', page).group(1)
    pair = re.search(r'name="pair" value="(\d+)"', page).group(1)
    questions = re.findall(r'type="radio" name="(\w+)" value="left"', page)
    return {"csrf": csrf, "pair": pair, **{q: "left" for q in questions}}


def test_a_participant_session_and_every_rule(methods, tmp_path):
    study = new_study(methods, tmp_path, pairs=3, seed=1)
    client = create_study_app(study).test_client()
    assert client.get("/pair").status_code == 303  # no participant yet
    start = client.get("/")
    assert start.status_code == 200 and "3 pairs" in start.get_data(as_text=True)
    assert "HttpOnly" in start.headers["Set-Cookie"] and "SameSite=Strict" in start.headers["Set-Cookie"]
    shown = []
    for k in range(3):
        page = client.get("/pair").get_data(as_text=True)
        assert f"Pair {k + 1} of 3" in page
        form = vote_form(page)
        assets = re.findall(r'data-mesh="/asset/([0-9a-f]{16}\.bin)"', page)
        assert len(assets) == 2
        v, f = decode_mesh(client.get(f"/asset/{assets[0]}").data)
        assert len(f) > 0 and v.shape[1] == 3
        # every kind of bad vote is refused, and none is stored
        assert client.post("/vote", data={**form, "csrf": "forged"}).status_code == 403
        assert client.post("/vote", data={k: v for k, v in form.items() if k != "csrf"}).status_code == 403
        assert client.post("/vote", data={**form, "pair": "999"}).status_code == 404
        assert client.post("/vote", data={**form, "pair": "x1"}).status_code == 404
        assert client.post("/vote", data={**form, "shape": "middle"}).status_code == 400
        assert client.post("/vote", data={**form, "extra": "1"}).status_code == 400
        for later in {"1", "2", "3"} - set(shown) - {form["pair"]}:  # pairs not shown yet: refused
            assert client.post("/vote", data={**form, "pair": later}).status_code == 409
        assert study_report(study)["votes"] == 2 * k
        shown.append(form["pair"])
        ok = client.post("/vote", data=form)
        assert ok.status_code == 303
        assert client.post("/vote", data=form).status_code == 409  # a replay is not a second vote
    assert sorted(shown) == ["1", "2", "3"]  # every pair once
    assert client.get("/pair").headers["Location"].endswith("/thanks")
    assert "Thank you" in client.get("/thanks").get_data(as_text=True)
    report = study_report(study)
    assert report["votes"] == 6 and report["participants"] == 1 and report["finished_participants"] == 1
    # the left side was chosen every time: A's share is the share of pairs with A on the left
    a_left = sum(r[3] for r in pairs_of(study))
    assert report["questions"]["shape"]["a_votes"] == a_left
    # files only from the study's own folder, by opaque name
    for url in ("/asset/..%2f..%2fs.sqlite", "/asset/../s.sqlite", "/asset/0000000000000000.bin",
                "/asset/s.sqlite", "/asset/%2e%2e", "/asset/" + "a" * 16 + ".png"):
        assert client.get(url).status_code == 404
    # no host path, no method name, no file name in any page
    for url in ("/", "/pair", "/thanks", "/asset/nope", "/vote"):
        text = client.get(url).get_data(as_text=True)
        assert str(tmp_path) not in text and "ours" not in text and "baseline" not in text and "sample-" not in text
        assert "Traceback" not in text


def test_per_participant_limit_and_separate_participants(methods, tmp_path):
    study = new_study(methods, tmp_path, pairs=5, seed=2)
    app = create_study_app(study, per_participant=2)
    for _ in range(3):
        client = app.test_client()
        client.get("/")
        for _ in range(2):
            assert client.post("/vote", data=vote_form(client.get("/pair").get_data(as_text=True))).status_code == 303
        assert client.get("/pair").headers["Location"].endswith("/thanks")
    report = study_report(study)
    assert report["participants"] == 3 and report["votes"] == 12


def start_server(study: Path) -> tuple[subprocess.Popen, str]:
    """``meshgpt-model study serve`` in its own process on a free port; returns it and its URL."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "meshgpt_model.cli", "study", "serve", str(study), "--port", "0"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, env=env, text=True)
    line = ""
    while "http://" not in line:
        line = proc.stderr.readline()
        if not line and proc.poll() is not None:
            raise RuntimeError("the server did not start")
    threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True).start()  # drain its log
    return proc, re.search(r"(http://127\.0\.0\.1:\d+)", line).group(1)


def run_participant(base: str, votes: int | None = None, timeout: float = 20.0) -> int:
    """Vote through the real server like a browser would; returns the votes sent."""
    import requests

    sent = 0
    with requests.Session() as s:
        s.get(base + "/", timeout=timeout)
        while votes is None or sent < votes:
            r = s.get(base + "/pair", timeout=timeout)
            if r.url.endswith("/thanks"):
                break
            form = vote_form(r.text)
            r = s.post(base + "/vote", data={**form, "shape": "right"}, timeout=timeout, allow_redirects=False)
            assert r.status_code == 303, r.text
            sent += 1
    return sent


def test_votes_survive_a_server_kill_and_concurrent_participants(methods, tmp_path):
    pytest.importorskip("requests")
    study = new_study(methods, tmp_path, pairs=6, seed=5)
    proc, base = start_server(study)
    try:
        assert run_participant(base, votes=2) == 2
        # 8 participants at once, each to the end
        results = []
        threads = [threading.Thread(target=lambda: results.append(run_participant(base))) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert results == [6] * 8
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    report = study_report(study)
    assert report["votes"] == (2 + 8 * 6) * 2 and report["participants"] == 9 and report["finished_participants"] == 8
    con = sqlite3.connect(study)
    dupes = con.execute("SELECT COUNT(*) FROM (SELECT 1 FROM votes GROUP BY participant, pair, question HAVING COUNT(*) > 1)").fetchone()[0]
    con.close()
    assert dupes == 0


def test_study_cli(methods, tmp_path):
    out = tmp_path / "cli.sqlite"
    runner = CliRunner()
    result = runner.invoke(model_cli, ["study", "create", "--a", str(methods[0]), "--b", str(methods[1]), "--out", str(out),
                                       "--pairs", "2", "--seed", "0", "--a-name", "MeshGPT", "--b-name", "PolyGen"])
    assert result.exit_code == 0, result.output
    assert "skipped B broken.obj" in result.output
    client = create_study_app(out).test_client()
    client.get("/")
    for _ in range(2):
        client.post("/vote", data={**vote_form(client.get("/pair").get_data(as_text=True)), "triangulation": "right"})
    result = runner.invoke(model_cli, ["study", "report", str(out), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["votes"] == 4 and report["methods"] == {"a": "MeshGPT", "b": "PolyGen"}
    assert report["questions"]["shape"]["votes"] == 2
    lo, hi = report["questions"]["shape"]["ci95"]
    assert lo <= report["questions"]["shape"]["share"] <= hi
    table = runner.invoke(model_cli, ["study", "report", str(out), str(out)]).output
    assert table.splitlines()[0] == "| Preference | vs PolyGen | vs PolyGen |" and "MeshGPT Shape" in table
    assert report_table([report]).count("votes)") == 2
    result = runner.invoke(model_cli, ["study", "create", "--a", str(methods[0]), "--b", str(methods[1]), "--out", str(out)])
    assert result.exit_code == 2 and "exists" in result.output and "Traceback" not in result.output
    not_a_study = tmp_path / "x.sqlite"
    not_a_study.write_text("hello")
    result = runner.invoke(model_cli, ["study", "report", str(not_a_study)])
    assert result.exit_code == 2 and "not a study" in result.output


def test_create_with_the_projects_renderer(methods, tmp_path):
    from PIL import Image

    study = new_study(methods, tmp_path, pairs=1, render="cycles", render_size=16, render_samples=1)
    con = sqlite3.connect(study)
    assets = [r[0] for r in con.execute("SELECT asset FROM meshes")]
    con.close()
    folder = tmp_path / "s.sqlite.files"
    for asset in assets:
        sheet = np.asarray(Image.open(folder / f"{asset}.png").convert("L"))
        assert sheet.shape == (32, 64) and sheet.min() < 200  # 4 x 2 views of 16 px, a mesh drawn
    client = create_study_app(study).test_client()
    client.get("/")
    page = client.get("/pair").get_data(as_text=True)
    sheets = re.findall(r'<img src="/asset/([0-9a-f]{16}\.png)"', page)
    assert sorted(sheets) == sorted(f"{a}.png" for a in assets)
    assert client.get(f"/asset/{sheets[0]}").status_code == 200
    assert client.get("/asset/renders").status_code == 404


def test_reference_shapes_on_the_first_page(methods, tmp_path):
    reference = write_method(tmp_path / "truth", [trimesh.creation.cone(0.4, 1.0 + 0.1 * i) for i in range(5)])
    plain = new_study(methods, tmp_path, "plain.sqlite", pairs=3, seed=7)
    study = new_study(methods, tmp_path, "ref.sqlite", pairs=3, seed=7, reference=reference, reference_count=2)
    assert pairs_of(study) == pairs_of(plain)  # references do not change the draw of the pairs
    client = create_study_app(study).test_client()
    page = client.get("/").get_data(as_text=True)
    shown = re.findall(r'data-mesh="/asset/([0-9a-f]{16}\.bin)"', page)
    assert len(shown) == 2 and "truth" not in page
    cone_faces = {len(trimesh.creation.cone(0.4, 1.0).faces)}
    for asset in shown:
        v, f = decode_mesh(client.get(f"/asset/{asset}").data)
        assert len(f) in cone_faces
    report = study_report(study)
    assert report["pairs"] == 3 and report["votes"] == 0
    assert "data-mesh" not in create_study_app(plain).test_client().get("/").get_data(as_text=True)
