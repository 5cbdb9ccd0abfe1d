"""The web apps in a real browser: headless Debian Chromium driven by selenium through
/usr/bin/chromedriver (no driver downloads). WebGL runs on SwiftShader (no GPU). Skipped, with the
reason, where Chromium, its driver or selenium is missing (``.ci/run`` installs them).

Set ``MESHGPT_SCREENSHOTS=<folder>`` to keep the screenshots (the README's come from here)."""

import io
import os
import re
import shutil
import tempfile
import threading
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from typer.testing import CliRunner

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
DRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
if not (os.path.exists(CHROMIUM) and os.path.exists(DRIVER)):
    pytest.skip("chromium and chromium-driver are not installed (apt-get install chromium chromium-driver)", allow_module_level=True)
webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed (pip install 'meshgpt[test]')")
pytest.importorskip("flask")

from selenium.webdriver.chrome.options import Options  # noqa: E402
from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support import expected_conditions  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402
from werkzeug.serving import make_server  # noqa: E402

FLAGS = (
    "--headless --no-sandbox --disable-gpu --disable-quic --no-first-run --disable-background-networking "
    "--disable-component-update --disable-sync --use-angle=swiftshader --enable-unsafe-swiftshader "
    "--window-size=1240,760 --hide-scrollbars"
).split()


@pytest.fixture(scope="module")
def browser():
    os.environ.setdefault("SE_OFFLINE", "true")  # selenium-manager must not fetch anything
    options = Options()
    for flag in FLAGS:
        options.add_argument(flag)
    profile = tempfile.mkdtemp(prefix="meshgpt-chromium-")
    options.add_argument(f"--user-data-dir={profile}")
    options.binary_location = CHROMIUM
    driver = webdriver.Chrome(service=Service(DRIVER), options=options)
    driver.set_page_load_timeout(30)
    yield driver
    driver.quit()
    shutil.rmtree(profile, ignore_errors=True)


def served(app):
    server = make_server("127.0.0.1", 0, app, threaded=True)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, f"http://127.0.0.1:{server.server_port}"


def keep(driver, name: str) -> None:
    folder = os.environ.get("MESHGPT_SCREENSHOTS")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        driver.save_screenshot(str(Path(folder) / name))


def wait_for_viewers(driver, count: int) -> None:
    WebDriverWait(driver, 30).until(lambda d: d.execute_script("return document.body.dataset.viewersReady"))
    ready, failed = driver.execute_script("return [document.body.dataset.viewersReady, document.body.dataset.viewersFailed]")
    assert (int(ready), int(failed)) == (count, 0)


def canvas_pixels(element) -> np.ndarray:
    canvas = element.find_element(By.TAG_NAME, "canvas")
    return np.asarray(Image.open(io.BytesIO(canvas.screenshot_as_png)).convert("L"), dtype=np.float64)


def test_browse_list_and_model_page_draw(browser, tokenized):
    from meshgpt_data.toolkit.browse import create_app, open_source

    source = open_source(tokenized)
    server, base = served(create_app(source))
    try:
        browser.get(base + "/?per_page=5")
        rows = browser.find_elements(By.CSS_SELECTOR, "a.model-link")
        assert len(rows) == min(5, len(source.catalog))
        keep(browser, "browse_list.png")
        category = source.catalog.categories[-1]
        browser.find_element(By.CSS_SELECTOR, f"select[name=category] option[value={category}]").click()
        browser.find_element(By.CSS_SELECTOR, "form.filters button").click()
        WebDriverWait(browser, 10).until(lambda d: f"category={category}" in d.current_url)
        want = sum(c == category for c in source.catalog.categories)
        assert browser.find_element(By.ID, "matched").text.startswith(f"{want} of {len(source.catalog)}")
        row = int(np.argmax(source.catalog.variants))
        browser.get(base + "/?per_page=500")
        browser.find_element(By.CSS_SELECTOR, f'a[href="/model/{row}"]').click()
        wait_for_viewers(browser, 3)  # original, decimated, quantized
        keep(browser, "browse_model.png")
        viewers = browser.find_elements(By.CSS_SELECTOR, ".viewer")
        with_wire = [canvas_pixels(v) for v in viewers]
        for pixels in with_wire:
            # the canvas really drew: not blank, a mesh covers part of it
            assert pixels.std() > 20 and 0.02 < (pixels < 200).mean() < 0.9
        browser.find_element(By.ID, "wireframe").click()
        without = [canvas_pixels(v) for v in viewers]
        # the original has the densest wireframe: taking it away lightens the image
        assert without[0].mean() > with_wire[0].mean() + 1
        assert all(np.abs(a - b).mean() > 0.1 for a, b in zip(with_wire, without))
    finally:
        server.shutdown()


def test_study_session_by_clicking(browser, tmp_path):
    from meshgpt_model.cli import app as model_cli
    from meshgpt_model.evaluate.study import create_study, study_report
    from meshgpt_model.evaluate.study.server import create_study_app

    for name, make in (("ours", lambda i: trimesh.creation.box(extents=(1, 0.6, 0.3 + 0.1 * i))),
                       ("baseline", lambda i: trimesh.creation.cylinder(0.4, 1.0, sections=6 + i))):
        (tmp_path / name).mkdir()
        for i in range(3):
            make(i).export(tmp_path / name / f"m{i}.obj")
    study = tmp_path / "study.sqlite"
    create_study(tmp_path / "ours", tmp_path / "baseline", study, pairs=3, seed=0, a_name="ours", b_name="baseline")
    server, base = served(create_study_app(study))
    try:
        browser.delete_all_cookies()
        browser.get(base + "/")
        browser.find_element(By.ID, "begin").click()
        for k in range(3):
            WebDriverWait(browser, 10).until(lambda d: d.find_element(By.ID, "progress").text.startswith(f"Pair {k + 1} of 3"))
            wait_for_viewers(browser, 2)
            left = canvas_pixels(browser.find_element(By.CSS_SELECTOR, "#side-left .viewer"))
            assert left.std() > 20
            if k == 0:
                keep(browser, "study_pair.png")
            assert str(tmp_path) not in browser.page_source
            browser.find_element(By.ID, "shape-left").click()
            browser.find_element(By.ID, "triangulation-right").click()
            old = browser.find_element(By.ID, "progress")
            browser.find_element(By.ID, "submit").click()
            WebDriverWait(browser, 10).until(expected_conditions.staleness_of(old))
        assert "Thank you" in browser.find_element(By.ID, "thanks").text
    finally:
        server.shutdown()
    report = study_report(study)
    assert report["votes"] == 6 and report["participants"] == 1
    import sqlite3

    con = sqlite3.connect(study)
    a_left = con.execute("SELECT SUM(a_left) FROM pairs").fetchone()[0]
    con.close()
    # shape: always left; triangulation: always right
    assert report["questions"]["shape"]["a_votes"] == a_left
    assert report["questions"]["triangulation"]["a_votes"] == 3 - a_left
    table = CliRunner().invoke(model_cli, ["study", "report", str(study)]).output
    shape_row = next(line for line in table.splitlines() if "ours Shape" in line)
    assert re.search(rf"{100 * a_left / 3:.2f}% .*\(3 votes\)", shape_row)
