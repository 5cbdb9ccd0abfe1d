"""Grid rendering (meshgpt_data.blender.grid): image size, content, visible edges, determinism, labels."""

import bpy  # noqa: I001  (must precede any pymeshlab import in this process)
import ctypes

import numpy as np
import pytest
import trimesh
from PIL import Image

from meshgpt_data.blender.grid import (
    BACKGROUND_RGB,
    CYCLES,
    WORKBENCH,
    grid_size,
    render_engine,
    render_grid,
)

CELL = 128
TITLES = ["fine", "coarse", "empty"]


def _canonical(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Centred on its bounding box, longest side 1 (the canonical frame is already z up)."""
    lo, hi = mesh.bounds
    return (mesh.vertices - (lo + hi) / 2) / (hi - lo).max(), np.asarray(mesh.faces)


def _box(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.creation.box((1.0, 0.7, 0.5))
    for _ in range(subdivisions):
        mesh = mesh.subdivide()
    return _canonical(mesh)


FINE = _box(3)  # 768 faces
COARSE = _box(0)  # 12 faces
CYLINDER = _canonical(trimesh.creation.cylinder(radius=0.4, height=1.5, sections=24))
ROWS = [
    [(*FINE, f"fine {len(FINE[1])} faces"), (*COARSE, f"coarse {len(COARSE[1])} faces"), None],
    [(*CYLINDER, f"cylinder {len(CYLINDER[1])} faces"), (*FINE, "fine again"), None],
]


def _data_counts() -> dict:
    kinds = ["objects", "meshes", "materials", "scenes", "cameras", "lights", "worlds", "images"]
    return {k: len(getattr(bpy.data, k)) for k in kinds}


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("render") / "grid.png"
    render_grid(ROWS, out, cell_size=CELL, titles=TITLES)
    return out


def _pixels(path) -> np.ndarray:
    with Image.open(path) as image:
        assert image.mode == "RGB"
        return np.asarray(image).astype(np.int16)


def _strip() -> int:
    """Height of a label strip: what the title strip adds to the image."""
    return grid_size(2, 3, CELL, titles=True)[1] - grid_size(2, 3, CELL, titles=False)[1]


def _cell(pixels: np.ndarray, r: int, c: int) -> np.ndarray:
    strip = _strip()
    y = strip + r * (CELL + strip)
    # 2-pixel inset: leave the separator lines out
    return pixels[y + 2 : y + CELL - 2, c * CELL + 2 : (c + 1) * CELL - 2]


def _label(pixels: np.ndarray, r: int, c: int) -> np.ndarray:
    strip = _strip()
    y = strip + r * (CELL + strip) + CELL
    return pixels[y + 1 : y + strip - 1, c * CELL + 2 : (c + 1) * CELL - 2]


def _dark_fraction(cell: np.ndarray) -> float:
    """Pixels of the edge colour (near black); shaded surfaces stay well above this."""
    return float((cell.max(axis=2) < 60).mean())


def test_engine_choice():
    assert render_engine() in (WORKBENCH, CYCLES)
    assert render_engine("cycles") == CYCLES and render_engine("workbench") == WORKBENCH
    with pytest.raises(ValueError):
        render_engine("opengl")


def test_size(grid):
    pixels = _pixels(grid)
    width, height = grid_size(2, 3, CELL, titles=True)
    assert pixels.shape == (height, width, 3)
    assert width == 3 * CELL and height > 2 * CELL


def test_cells_not_blank(grid):
    pixels = _pixels(grid)
    background = np.array(BACKGROUND_RGB)
    for r, c in [(0, 0), (0, 1), (1, 0), (1, 1)]:
        cell = _cell(pixels, r, c)
        mesh = np.abs(cell - background).max(axis=2) > 10
        assert 0.1 < mesh.mean() < 0.9, (r, c)  # the mesh covers part of the cell
        assert cell.std() > 20, (r, c)
        # shaded surface: several distinct light shades besides edges and background
        surface = cell[mesh & (cell.max(axis=2) > 100)]
        assert len(surface) > 100 and np.ptp(surface.mean(axis=1)) > 30, (r, c)
    for r in (0, 1):  # the empty cells are uniform
        assert _cell(pixels, r, 2).std() == 0


def _edge_fraction(edged: np.ndarray, plain: np.ndarray) -> float:
    """Pixels the edge lines darkened (against the same render without edges). Dense meshes get
    fainter lines (grid.MAX_EDGE_COVERAGE), so edges are told by the change, not by a colour."""
    return float((plain.astype(int).max(axis=2) - edged.astype(int).max(axis=2) > 25).mean())


def test_edges_visible(grid, tmp_path):
    pixels = _pixels(grid)
    plain_path = tmp_path / "plain.png"
    render_grid(ROWS, plain_path, cell_size=CELL, titles=TITLES, line_width=0)
    plain = _pixels(plain_path)
    fine = _edge_fraction(_cell(pixels, 0, 0), _cell(plain, 0, 0))
    coarse = _edge_fraction(_cell(pixels, 0, 1), _cell(plain, 0, 1))
    assert _dark_fraction(_cell(pixels, 0, 1)) > 0.002  # even 12 faces show their edges, in full strength
    assert fine > 3 * coarse
    # the same mesh renders the same wherever its cell is
    assert np.array_equal(_cell(pixels, 0, 0), _cell(pixels, 1, 1))


def test_labels_and_titles(grid):
    pixels = _pixels(grid)
    strip = _strip()
    for c in range(3):  # every column title is drawn in its own column
        title = pixels[1 : strip - 1, c * CELL + 2 : (c + 1) * CELL - 2]
        assert title.std() > 10 and title.min() < 100, c
    for r, c in [(0, 0), (0, 1), (1, 0), (1, 1)]:
        label = _label(pixels, r, c)
        assert label.std() > 10 and label.min() < 100, (r, c)
    assert _label(pixels, 0, 2).std() == 0  # an empty cell has no label


def test_deterministic_and_clean(grid, tmp_path, capfd):
    before = _data_counts()
    again = tmp_path / "again.png"
    render_grid(ROWS, again, cell_size=CELL, titles=TITLES)
    assert np.array_equal(_pixels(again), _pixels(grid))
    assert again.read_bytes() == grid.read_bytes()
    # nothing leaks into bpy.data between renders
    assert _data_counts() == before
    # Blender's "Saved: ..." lines went to stderr, not stdout (flush C stdio to be sure)
    ctypes.CDLL(None).fflush(None)
    assert capfd.readouterr().out == ""


def test_cycles_fallback(tmp_path):
    """The fallback engine renders the same layout with shaded faces and visible edges."""
    out = tmp_path / "cycles.png"
    rows = [[(*FINE, "fine"), (*COARSE, "coarse")]]
    render_grid(rows, out, cell_size=96, engine="cycles")
    with Image.open(out) as image:
        assert image.size == grid_size(1, 2, 96)
        pixels = np.asarray(image).astype(np.int16)
    fine, coarse = pixels[2:94, 2:94], pixels[2:94, 98:190]
    assert fine.std() > 20 and coarse.std() > 20
    render_grid(rows, tmp_path / "plain.png", cell_size=96, engine="cycles", line_width=0)
    with Image.open(tmp_path / "plain.png") as image:
        plain = np.asarray(image).astype(np.int16)
    assert _edge_fraction(fine, plain[2:94, 2:94]) > 2 * _edge_fraction(coarse, plain[2:94, 98:190]) > 0
    assert _dark_fraction(coarse) > 0


def test_ragged_rows_and_bad_input(tmp_path):
    out = tmp_path / "ragged.png"
    render_grid([[(*COARSE, "a")], [None, None, None]], out, cell_size=48)
    with Image.open(out) as image:
        assert image.size == grid_size(2, 3, 48)
    with pytest.raises(ValueError):
        render_grid([], tmp_path / "none.png")
    with pytest.raises(ValueError):
        bad = (COARSE[0], COARSE[1] + 100, "bad")
        render_grid([[bad]], tmp_path / "bad.png", cell_size=48)


def _grown(mask: np.ndarray, pixels: int) -> np.ndarray:
    grown = mask.copy()
    for _ in range(pixels):
        grown[1:] |= grown[:-1].copy()
        grown[:-1] |= grown[1:].copy()
        grown[:, 1:] |= grown[:, :-1].copy()
        grown[:, :-1] |= grown[:, 1:].copy()
    return grown


def test_sliver_edges_stay_on_the_surface(decimated, tmp_path):
    """Every edge pixel lies on the surface Blender rendered (grown by 3 px for the line width):
    slivers show as slivers, not as spikes shooting out of the model. The decimated sample
    lamps have slivers on a thin pole and dissolved caps; the Wireframe modifier used before
    drew their edges far out of the model (this test fails on it)."""
    from meshgpt_data.formats.decimated import DecimatedDataset

    ds = DecimatedDataset(decimated)
    meshes = [ds[i].selected for i in ds.ids if i.startswith("03636649/")]
    assert meshes
    size = 160
    rows = [[(m.vertices, m.faces, "")] for m in meshes]
    plain, edged = tmp_path / "plain.png", tmp_path / "edged.png"
    render_grid(rows, plain, cell_size=size, line_width=0)
    render_grid(rows, edged, cell_size=size)
    background = np.array(BACKGROUND_RGB)
    surface = np.abs(_pixels(plain) - background).max(axis=2) > 10
    dark = _pixels(edged).max(axis=2) < 60
    assert surface.sum() > 100 * len(meshes) and dark.sum() > 100 * len(meshes)  # both drawn
    assert not (dark & ~_grown(surface, 3)).any()
