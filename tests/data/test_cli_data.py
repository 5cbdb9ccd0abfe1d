"""meshgpt-data as a new user meets it: mistakes answered in one line under the option's name,
the right exit codes, what a stopped run left, and figures that read right (preview, stats,
browse)."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from meshgpt_data.decimate.config import DecimateConfig
from meshgpt_data.decimate.stage import decimate_tree
from meshgpt_data.console.app import counted

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[2]


def data_cli(*args, timeout=300):
    return subprocess.run([str(BIN / "meshgpt-data"), *map(str, args)], capture_output=True, text=True, timeout=timeout)


def error_line(r) -> str:
    """The last line of stderr (click prints its usage lines above), asserting no traceback."""
    assert "Traceback" not in r.stderr, r.stderr
    return r.stderr.strip().splitlines()[-1]


@pytest.mark.parametrize("option,value,expected", [
    ("--angles", "70-1", "Error: Invalid value for '--angles': the range '70-1' runs backwards; write it low to high (1-70)"),
    ("--angles", "1-x", "Error: Invalid value for '--angles': '1-x' is not an angle or a range of whole degrees"),
    ("--delimit", "foo", "Error: Invalid value for '--delimit': 'foo' is not a delimit flag; use none or a "
                         "comma-separated list of normal, material, seam, sharp, uv"),
    ("--up-axis", "w", "Error: Invalid value for '--up-axis': Value error, 'w' is not one of 'x', 'y', 'z'."),
    ("--select", "best", "Error: Invalid value for '--select': Value error, 'best' is not one of 'paper', 'within-limit'"),
])
def test_decimate_options_are_checked_with_a_clear_line(sample_tree, tmp_path, option, value, expected):
    r = data_cli("decimate", sample_tree, "--out", tmp_path / "d", option, value)
    assert r.returncode == 2
    assert error_line(r).startswith(expected)
    assert not (tmp_path / "d").exists()


def test_export_onto_a_file_is_an_input_error(tokenized, tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("keep me")
    r = data_cli("export", tokenized, "--out", readme)
    assert r.returncode == 2
    assert error_line(r) == f"error: --out {readme} is a file; export writes a folder (<synset>/<model_id>.obj and manifest.jsonl)"
    assert readme.read_text() == "keep me"


@pytest.mark.slow
def test_preview_names_the_dataset_given_and_prints_no_egl_noise(tokenized, tmp_path):
    r = data_cli("preview", tokenized, "--ids", "nosuch/id", "--out", tmp_path / "p.png")
    assert r.returncode == 2
    line = error_line(r)
    assert line.startswith(f"error: {tokenized} holds no model nosuch/id (it holds ")
    assert "KeyError" not in line and "'nosuch/id'" not in line
    out = tmp_path / "ok.png"
    r = data_cli("preview", tokenized, "--count", "1", "--out", out)
    assert r.returncode == 0, r.stderr
    assert r.stderr.strip().splitlines() == [f"wrote {out}"]  # no EGL_BAD_MATCH lines from Blender's GPU start
    assert "2>/dev/null" not in (ROOT / "pipelines" / "quickstart.sh").read_text()


class StopAfter:
    """A decimate progress hook that stops the run (as Ctrl-C does) after ``n`` finished models."""

    def __init__(self, n: int):
        self.n, self.done = n, 0

    def discovering(self, *args):
        pass

    def planned(self, *args):
        pass

    def start(self, *args, **kwargs):
        pass

    def advance(self, result=None):
        self.done += 1
        if self.done >= self.n:
            raise KeyboardInterrupt


def test_info_on_a_stopped_decimate_shows_what_is_staged(sample_tree, tmp_path):
    out = tmp_path / "stopped"
    config = DecimateConfig(shard_size=8, timeout=120, angles=(1.0, 10.0, 45.0), limit=4)
    with pytest.raises(KeyboardInterrupt):
        decimate_tree(sample_tree, out, config, workers=1, progress=StopAfter(2))
    staged = list((out / "staging").glob("*.npz"))
    assert len(staged) >= 2
    r = data_cli("info", out, "--json")
    report = json.loads(r.stdout)
    assert report["complete"] is False and report["models"] == 0
    assert report["staged"]["models"] == len(staged) == report["staged"]["kept"] + report["staged"]["rejected"]
    r = data_cli("info", out)
    text = " ".join(r.stdout.split())
    assert f"staged (not in a shard yet) │ {len(staged)}" in text
    assert f"incomplete: a run was stopped; {len(staged)} models finished and staged" in text
    assert "Rerun the same command to finish it" in text


def test_stats_plot_counts_in_whole_numbers(tokenized):
    import matplotlib.pyplot as plt

    from meshgpt_data.toolkit.stats import stats_figure

    fig = stats_figure(tokenized)
    try:
        count_axes = [ax for ax in fig.axes if ax.get_ylabel() in ("models", "meshes")]
        assert len(count_axes) == 5
        for ax in count_axes:
            ticks = [t for t in ax.get_yticks() if ax.get_ylim()[0] <= t <= ax.get_ylim()[1]]
            assert ticks and all(float(t).is_integer() for t in ticks), (ax.get_title(), ticks)
    finally:
        plt.close(fig)


def test_browse_shows_the_hausdorff_distance_under_the_decimated_mesh_only(tokenized):
    pytest.importorskip("flask")
    from meshgpt_data.toolkit.browse import create_app, open_source

    client = create_app(open_source(tokenized)).test_client()
    page = client.get("/model/0").get_data(as_text=True)
    captions = dict(re.findall(r"<figcaption><b>(\w+)</b>:(.*?)</figcaption>", page, re.S))
    assert "Hausdorff" in captions["decimated"]
    assert "Hausdorff" not in captions["quantized"] and "Hausdorff" not in captions.get("original", "")


def test_dense_originals_stay_readable_in_the_preview():
    """An over-tessellated mesh (a box subdivided to 3,072 faces, like the sample originals) keeps
    its shading: the edges it would draw are thinned to cover at most MAX_EDGE_COVERAGE of its
    surface, while a 12-face box keeps full-strength edges."""
    from meshgpt_data.blender.grid import MAX_EDGE_COVERAGE, edge_coverage, edge_overlay, limit_edge_coverage, render_meshes

    def box(subdivisions):
        mesh = trimesh.creation.box((1.0, 0.7, 0.5))
        for _ in range(subdivisions):
            mesh = mesh.subdivide()
        return np.asarray(mesh.vertices), np.asarray(mesh.faces)

    size = 96
    dense, coarse = box(4), box(0)
    plain = render_meshes([dense, coarse], size, line_width=0)
    edged = render_meshes([dense, coarse], size)
    surface = [np.abs(p.astype(int) - 255).max(axis=2) > 10 for p in plain]
    luminance = [e.mean(axis=2)[s].mean() for e, s in zip(edged, surface)]
    shaded = [p.mean(axis=2)[s].mean() for p, s in zip(plain, surface)]
    assert luminance[0] > 0.6 * shaded[0]  # the dense box is not drawn near-black
    raw = edge_overlay(*dense, size)
    assert edge_coverage(raw, surface[0]) > MAX_EDGE_COVERAGE  # it would have been
    assert edge_coverage(limit_edge_coverage(raw, surface[0]), surface[0]) <= MAX_EDGE_COVERAGE + 0.01
    sparse = edge_overlay(*coarse, size)
    assert limit_edge_coverage(sparse, surface[1]) is sparse  # sparse meshes: edges as before


def test_counted_nouns():
    assert [counted(1, "mesh"), counted(2, "mesh"), counted(1, "model"), counted(3, "vertex"), counted(1_000, "OBJ file")] == \
        ["1 mesh", "2 meshes", "1 model", "3 vertices", "1,000 OBJ files"]
