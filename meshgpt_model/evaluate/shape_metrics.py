"""The paper's shape metrics (Table 1; appendix "Metrics"): MMD, COV and 1-NNA with Chamfer distance.

Definitions (``S_g`` generated, ``S_r`` reference, ``D`` the Chamfer distance)::

    MMD(S_g, S_r)   = 1/|S_r| sum_{Y in S_r} min_{X in S_g} D(X, Y)          (reported x 10^3)
    COV(S_g, S_r)   = |{argmin_{Y in S_r} D(X, Y) : X in S_g}| / |S_r|       (percent)
    1-NNA(S_g, S_r) = (sum_X 1[N_X in S_g] + sum_Y 1[N_Y in S_r]) / (|S_g| + |S_r|)   (percent)

where ``N_X`` is the nearest shape to ``X`` in ``S_g u S_r`` other than ``X`` itself. A shape's
nearest neighbour counts as its own set only when it is *strictly* closer than the nearest shape of
the other set (ties go to the other set, so a set compared with a copy of itself scores 0 %, the
memorisation extreme; 50 % is the ideal).

Chamfer distance, as in the point-cloud generation work the paper follows (PointFlow, LION,
HyperDiffusion): the mean squared distance from each point to the nearest point of the other cloud,
summed over both directions::

    D(X, Y) = 1/|X| sum_x min_y |x - y|^2 + 1/|Y| sum_y min_x |x - y|^2

Point clouds: 2048 points drawn uniformly by area on each mesh's surface (trimesh), with a seed
derived from the global seed and the mesh's content (its vertex and face arrays), so a shape
always gets the same points whatever its file name, whatever else is in the set and in whatever
order; two bit-identical meshes get identical clouds (a set against itself scores MMD 0, up to
float32 rounding of about 1e-8, and COV 100 %). Vertices no face uses are dropped first: they
must not set the bounding box or count in |V|.
Two samplings of the *same* surface with different seeds are not at distance 0: at 2048 points the
Chamfer distance between them is a noise floor (about 0.4 x 10^-3 on the bundled sample shapes).

Normalisation (both sets alike, before sampling):

* ``"longest-side"`` (default for MMD/COV/1-NNA): bounding box centred at the origin, longest side
  scaled to 1: the paper's data normalisation, the frame the training meshes and samples live in.
  Aspect ratios are kept, so a squashed generation is penalised.
* ``"per-axis"`` (shape novelty, paper Sec. 4.3): every axis scaled to [0, 1] independently ("centred
  within [0,1]^3 and scaled to the extremes of this cube"), which discounts the per-axis scale
  augmentation of generated shapes.
* ``"none"``: the coordinates as read.

Computation: all pairs in torch, on the CPU or CUDA. Squared distances come from one small matmul
of augmented coordinates (``[x, |x|^2, 1] . [-2y, 1, |y|^2]``, both clouds shifted by the query
cloud's centre, so precision does not depend on where the shapes are); the ``(P, P)`` distance matrix of a
pair is never held whole on the CPU: rows are processed in tiles sized to stay in cache, and on
CUDA many pairs are processed at once within a memory budget. Row and column minima are exact
whatever the tiling; the means are accumulated in float64, so the figures do not depend on the
tile sizes or the device beyond float32 rounding of the individual squared distances.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..train.device import resolve_device

#: Points per shape (paper appendix).
NUM_POINTS = 2048
NORMALIZATIONS = ("longest-side", "per-axis", "none")
#: Label for samples whose category cannot be told from their path.
UNASSIGNED = "unassigned"


# --------------------------------------------------------------------------- point clouds


def normalize_vertices(vertices: np.ndarray, mode: str = "longest-side") -> np.ndarray:
    """Normalise a shape (see the module docstring).

    vertices : (V, 3) float. Returns (V, 3) float64. Raises ValueError for a shape of zero extent
    (``longest-side``) or of zero extent along any axis (``per-axis``: a flat shape cannot be
    stretched to the cube; it is moved to [0,1] along the other axes and left flat at 0.5).
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if mode == "none":
        return v.copy()
    if len(v) == 0 or not np.isfinite(v).all():
        raise ValueError("vertices empty or not finite")
    lo, hi = v.min(axis=0), v.max(axis=0)
    extent = hi - lo
    if mode == "longest-side":
        if extent.max() <= 0:
            raise ValueError("the shape has zero extent")
        return (v - (lo + hi) / 2) / extent.max()
    if mode == "per-axis":
        if extent.max() <= 0:
            raise ValueError("the shape has zero extent")
        scale = np.where(extent > 0, extent, 1.0)
        return (v - lo) / scale + np.where(extent > 0, 0.0, 0.5)  # a flat axis sits at the centre
    raise ValueError(f"unknown normalisation {mode!r}; choose from {NORMALIZATIONS}")


def shape_seed(vertices: np.ndarray, faces: np.ndarray, seed: int = 0) -> int:
    """A 63-bit seed for one shape from the global seed and the mesh's arrays (stable across runs).

    vertices : (V, 3) float (hashed as float64); faces : (F, 3) int (hashed as int64).
    """
    h = hashlib.sha256(int(seed).to_bytes(8, "little", signed=True))
    h.update(np.ascontiguousarray(vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    return int.from_bytes(h.digest()[:8], "little") >> 1


def surface_points(vertices: np.ndarray, faces: np.ndarray, count: int = NUM_POINTS, seed: int = 0) -> np.ndarray:
    """``count`` points uniform by area on the surface of a triangle mesh.

    vertices : (V, 3) float; faces : (F, 3) int. Returns (count, 3) float32. Raises ValueError
    when the mesh has no faces, indices out of range or zero surface area.
    """
    import trimesh

    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(f) == 0:
        raise ValueError("the mesh has no faces")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError("a face index is outside the vertices")
    mesh = trimesh.Trimesh(v, f, process=False, validate=False)
    if not np.isfinite(mesh.area) or mesh.area <= 0:
        raise ValueError("the mesh has zero surface area")
    points, _ = trimesh.sample.sample_surface(mesh, int(count), seed=np.random.default_rng(seed))
    return np.asarray(points, dtype=np.float32)


@dataclass
class PointSet:
    """Point clouds of one set of shapes, with what the metrics report about them.

    keys : one per valid shape (file path relative to the samples folder, or model id).
    categories : one per valid shape. points : (N, P, 3) float32. vertices, faces : (N,) int64
    sizes as read (coincident vertices counted once). invalid : ``{"key", "reason"}`` per shape
    that could not be sampled (no faces, zero area, unreadable file, ...), left out of the metrics.
    """

    keys: list[str]
    categories: list[str]
    points: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    invalid: list[dict] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.keys)

    def subset(self, mask: np.ndarray) -> PointSet:
        idx = np.flatnonzero(mask)
        return PointSet([self.keys[i] for i in idx], [self.categories[i] for i in idx], self.points[idx],
                        self.vertices[idx], self.faces[idx], [])


def _referenced(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """``(V', 3) float64`` vertices that faces use and ``(F, 3) int64`` faces re-indexed; ValueError
    for arrays of the wrong shape, no faces or indices out of range."""
    from meshgpt_data.mesh.geometry import remove_unreferenced_vertices

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
    if len(f) == 0:
        raise ValueError("the mesh has no faces")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be integers, not {f.dtype}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError("a face index is outside the vertices")
    return remove_unreferenced_vertices(v, f)


#: A loader yields ``(key, category, vertices, faces)`` or ``(key, category, error message)``.
ShapeItem = tuple


def build_point_set(items, count: int = NUM_POINTS, normalization: str = "longest-side", seed: int = 0,
                    progress: bool = True, label: str = "points") -> PointSet:
    """Sample every shape of ``items`` (see :data:`ShapeItem`) into a :class:`PointSet`."""
    if normalization not in NORMALIZATIONS:
        raise ValueError(f"unknown normalisation {normalization!r}; choose from {NORMALIZATIONS}")
    items = list(items)
    keys, cats, clouds, nv, nf, invalid = [], [], [], [], [], []
    with _progress(progress) as bar:
        task = bar.add_task(label, total=len(items))
        for item in items:
            key, category = item[0], item[1]
            if len(item) == 3:
                invalid.append({"key": key, "reason": str(item[2])})
            else:
                try:
                    vertices, faces = _referenced(item[2], item[3])
                    v = normalize_vertices(vertices, normalization)
                    clouds.append(surface_points(v, faces, count, shape_seed(vertices, faces, seed)))
                except ValueError as e:
                    invalid.append({"key": key, "reason": str(e)})
                else:
                    keys.append(key)
                    cats.append(category)
                    nv.append(len(np.unique(vertices, axis=0)))
                    nf.append(len(faces))
            bar.advance(task)
    points = np.stack(clouds) if clouds else np.zeros((0, count, 3), np.float32)
    return PointSet(keys, cats, points, np.asarray(nv, np.int64), np.asarray(nf, np.int64), invalid)


# --------------------------------------------------------------------------- loaders


def sample_items(folder: str | Path, up_axis: str = "z", default_category: str = UNASSIGNED):
    """Generated meshes under ``folder`` (OBJ/PLY/OFF/STL/GLB, searched recursively, sorted).

    A mesh's category is the name of its first folder under ``folder``; meshes directly in
    ``folder`` get ``default_category``. ``up_axis``: the files' vertical axis (``z`` for this
    project's samples, which are in the canonical frame; ``y`` for ShapeNet-style files).
    Yields :data:`ShapeItem`; files that cannot be read yield an error item instead of raising.
    """
    from meshgpt_data.mesh.geometry import UP_AXIS_PERMUTATIONS, GeometryError
    from meshgpt_data.mesh.reading import mesh_files, read_mesh

    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"samples folder {folder} does not exist")
    if up_axis not in UP_AXIS_PERMUTATIONS:
        raise ValueError(f"up axis must be one of {sorted(UP_AXIS_PERMUTATIONS)}")
    files = mesh_files(folder)
    if not files:
        raise ValueError(f"no mesh files (.obj .ply .off .stl .glb) under {folder}")
    perm = UP_AXIS_PERMUTATIONS[up_axis]
    for path in files:
        rel = path.relative_to(folder)
        key = rel.as_posix()
        category = rel.parts[0] if len(rel.parts) > 1 else default_category
        try:
            v, f = read_mesh(path)
            v, f = _referenced(v, f)
        except GeometryError as e:
            yield key, category, f"{e.reason}: {e}"
            continue
        except Exception as e:  # noqa: BLE001  (a loader's odd failure for one file must not end the run)
            yield key, category, f"unreadable: {type(e).__name__}: {e}"
            continue
        yield key, category, v[:, list(perm)], f


def dataset_items(path: str | Path, split: str | None = None, category: Sequence[str] | None = None):
    """The selected (un-augmented) meshes of a tokenized dataset, dequantized to bin centres.

    ``split``: train, test, pretrain or None (all); ``category``: names or synset ids, or None.
    Yields :data:`ShapeItem` ``(model id, category, vertices, faces)``. Raises ValueError when the
    selection is empty.
    """
    from meshgpt_data.formats.tokenized import TokenizedDataset
    from meshgpt_data.mesh.quantize import dequantize

    ds = TokenizedDataset(path, split=split, category=list(category) if category else None)
    if len(ds) == 0:
        raise ValueError(f"no meshes in {path} for split={split or 'all'} category={list(category or []) or 'all'}")
    for mesh in ds:
        yield mesh.id, mesh.category, dequantize(mesh.vertices, ds.levels), mesh.faces


# --------------------------------------------------------------------------- Chamfer


def _query_side(points: torch.Tensor) -> torch.Tensor:
    """``(N, P, 5)`` rows ``[x, |x|^2, 1]``; with :func:`_reference_side`, ``lhs[i] @ rhs[j]`` gives
    squared distances."""
    sq = (points * points).sum(-1, keepdim=True)  # (N, P, 1)
    return torch.cat([points, sq, torch.ones_like(sq)], -1)


def _reference_side(points: torch.Tensor) -> torch.Tensor:
    """``(N, 5, P)`` columns ``[-2y, 1, |y|^2]``."""
    sq = (points * points).sum(-1, keepdim=True)
    return torch.cat([-2 * points, torch.ones_like(sq), sq], -1).transpose(1, 2).contiguous()


def _tiles(device: torch.device, n_points: int, tile_bytes: int | None) -> tuple[int, int]:
    """``(references per chunk, query rows per tile)`` for one ``(refs, rows, P)`` float32 block."""
    if tile_bytes is None:
        # CPU: ~4 MB blocks stay in cache; CUDA: large blocks keep the GPU busy
        tile_bytes = 4 << 20 if device.type == "cpu" else 1 << 30
    per_row = 4 * n_points
    rows = max(1, min(n_points, tile_bytes // (per_row * 16)))
    refs = max(1, tile_bytes // (per_row * rows))
    return refs, rows


def chamfer_matrix(a: np.ndarray, b: np.ndarray | None = None, device: str = "cpu", tile_bytes: int | None = None,
                   progress: bool = True, label: str = "chamfer") -> np.ndarray:
    """Chamfer distances of every cloud of ``a`` to every cloud of ``b`` (or of ``a`` to ``a``).

    a : (N, P, 3) float, b : (M, Q, 3) float or None. Returns (N, M) float64 (or (N, N) with a
    zero diagonal, each unordered pair computed once, when ``b`` is None). ``tile_bytes`` bounds the
    working block (default: 4 MB on CPU, 1 GB on CUDA); results do not depend on it beyond float
    rounding. For each query cloud both clouds are shifted (in float64) by the query's centre
    (distances unchanged), so the float32 expansion ``|x|^2 + |y|^2 - 2 x.y`` works near the
    origin, where it is most precise, wherever the shapes lie.
    """
    dev = resolve_device(device)
    symmetric = b is None
    a = np.asarray(a, dtype=np.float64)
    b = a if symmetric else np.asarray(b, dtype=np.float64)
    n, m = len(a), len(b)
    out = np.zeros((n, m), dtype=np.float64)
    if n == 0 or m == 0:
        return out
    # the shift is exact in float64; float32 then only holds coordinates relative to the query
    ta64 = torch.as_tensor(a, dtype=torch.float64, device=dev)
    tb64 = ta64 if symmetric else torch.as_tensor(b, dtype=torch.float64, device=dev)
    p, q = ta64.shape[1], tb64.shape[1]
    refs, rows = _tiles(dev, q, tile_bytes)
    total = n * (n - 1) // 2 if symmetric else n * m
    with torch.inference_mode(), _full_fp32_matmul(), _progress(progress) as bar:
        task = bar.add_task(label, total=total)
        for i in range(n):
            start = i + 1 if symmetric else 0
            centre = ta64[i].mean(0)
            lhs = _query_side((ta64[i] - centre).float()[None])[0]  # (P, 5)
            for j0 in range(start, m, refs):
                j1 = min(m, j0 + refs)
                rhs = _reference_side((tb64[j0:j1] - centre).float())  # (R, 5, Q)
                row_sum = torch.zeros(j1 - j0, dtype=torch.float64, device=dev)
                col_min = None
                for r0 in range(0, p, rows):
                    d = torch.matmul(lhs[r0:r0 + rows], rhs)  # (R, rows, Q) squared distances
                    row_sum += d.amin(2).clamp_min_(0).sum(1, dtype=torch.float64)
                    c = d.amin(1)  # (R, Q)
                    col_min = c if col_min is None else torch.minimum(col_min, c)
                cd = row_sum / p + col_min.clamp_min_(0).sum(1, dtype=torch.float64) / q
                out[i, j0:j1] = cd.cpu().numpy()
                bar.advance(task, j1 - j0)
    if symmetric:
        out = np.triu(out, 1)
        out = out + out.T
    return out


def nearest_references(query: np.ndarray, reference: np.ndarray | None = None, k: int = 1, candidates: int = 0,
                       coarse_points: int = 256, device: str = "cpu", tile_bytes: int | None = None,
                       progress: bool = True, label: str = "nearest") -> tuple[np.ndarray, np.ndarray]:
    """Each query cloud's ``k`` nearest reference clouds by Chamfer distance, nearest first.

    query : (N, P, 3) float; reference : (M, Q, 3) float, or None for the query set itself (a
    cloud is then not its own neighbour). Returns distances (N, k) float64 and indices (N, k)
    int64 into ``reference``.

    ``candidates`` 0: every pair at full resolution (:func:`chamfer_matrix`). ``candidates`` C > 0:
    every pair is scored first on the clouds' first ``coarse_points`` points (the points of
    :func:`surface_points` are drawn independently, so a prefix is a smaller uniform sample of
    the same surface; about (P / coarse_points)^2 times cheaper), and only each query's C best
    (at least ``k``) at full resolution. The distances returned are always full-resolution
    Chamfer distances; the neighbours are the exhaustive ones whenever each query's true ``k``
    nearest are among its C best coarse ones (check with ``candidates=0`` on a subset).
    """
    same = reference is None
    ref = query if same else reference
    n, m = len(query), len(ref)
    k = min(k, m - 1 if same else m)
    if n == 0 or k < 1:
        return np.zeros((n, 0)), np.zeros((n, 0), np.int64)
    if candidates <= 0 or candidates >= (m - 1 if same else m):
        d = chamfer_matrix(query, None if same else ref, device, tile_bytes, progress, label)
        if same:
            np.fill_diagonal(d, np.inf)
        order = np.argsort(d, axis=1, kind="stable")[:, :k]
        return np.take_along_axis(d, order, 1), order.astype(np.int64)
    coarse = chamfer_matrix(query[:, :coarse_points], None if same else ref[:, :coarse_points], device, tile_bytes,
                            progress, f"{label} (coarse, {coarse_points} points)")
    if same:
        np.fill_diagonal(coarse, np.inf)
    short = np.argsort(coarse, axis=1, kind="stable")[:, : max(candidates, k)]  # (N, C)
    distances, indices = np.empty((n, k)), np.empty((n, k), np.int64)
    with _progress(progress) as bar:
        task = bar.add_task(f"{label} (full, {candidates} candidates)", total=n)
        for i in range(n):
            exact = chamfer_matrix(query[i : i + 1], ref[short[i]], device, tile_bytes, False)[0]  # (C,)
            order = np.argsort(exact, kind="stable")[:k]
            distances[i], indices[i] = exact[order], short[i][order]
            bar.advance(task)
    return distances, indices


@contextlib.contextmanager
def _full_fp32_matmul():
    """Full float32 matmuls for the duration: TF32 (10-bit mantissa; on when a process set
    ``torch.set_float32_matmul_precision("high")``) would wreck the ``|x|^2 + |y|^2 - 2 x.y``
    expansion, whose terms are ~1000x the small squared distances that matter."""
    previous = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision("highest")
    try:
        yield
    finally:
        torch.set_float32_matmul_precision(previous)


def chamfer_reference(x: np.ndarray, y: np.ndarray) -> float:
    """The Chamfer distance of two clouds by brute force in float64 (for tests and checks).

    x : (P, 3), y : (Q, 3) float.
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    d = ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)
    return float(d.min(1).mean() + d.min(0).mean())


# --------------------------------------------------------------------------- metrics


def metrics_from_distances(d_gr: np.ndarray, d_gg: np.ndarray, d_rr: np.ndarray) -> dict:
    """MMD (raw, not scaled), COV (fraction) and 1-NNA (fraction) from Chamfer matrices.

    d_gr : (N, M) generated x reference; d_gg : (N, N); d_rr : (M, M) (diagonals ignored).
    """
    n, m = d_gr.shape
    if n == 0 or m == 0:
        raise ValueError("both sets need at least one shape")
    mmd = float(d_gr.min(axis=0).mean())
    cov = len(np.unique(d_gr.argmin(axis=1))) / m
    inf = np.inf

    def own_nearest(d_own: np.ndarray) -> np.ndarray:
        if len(d_own) < 2:
            return np.full(len(d_own), inf)
        d = d_own.astype(np.float64, copy=True)
        np.fill_diagonal(d, inf)
        return d.min(axis=1)

    g_own, r_own = own_nearest(d_gg), own_nearest(d_rr)
    g_right = g_own < d_gr.min(axis=1)  # strictly closer to its own set
    r_right = r_own < d_gr.min(axis=0)
    nna = (int(g_right.sum()) + int(r_right.sum())) / (n + m)
    return {"mmd": mmd, "cov": cov, "1nna": nna}


@dataclass
class GenerationReport:
    """What ``evaluate generation`` reports (figures in the paper's units)."""

    overall: dict
    categories: dict[str, dict]
    settings: dict
    invalid_samples: list[dict]
    unmatched_categories: list[str]

    def to_dict(self) -> dict:
        return {**self.overall, "categories": self.categories, "settings": self.settings,
                "invalid_samples": self.invalid_samples, "unmatched_categories": self.unmatched_categories}


def _row(metrics: dict, gen: PointSet, ref: PointSet) -> dict:
    return {
        "mmd": metrics["mmd"] * 1e3,  # x 10^3, as in the paper
        "cov": metrics["cov"] * 100,
        "1nna": metrics["1nna"] * 100,
        "mean_vertices": float(gen.vertices.mean()),
        "mean_faces": float(gen.faces.mean()),
        "generated": len(gen),
        "reference": len(ref),
    }


def evaluate_sets(gen: PointSet, ref: PointSet, device: str = "cpu", tile_bytes: int | None = None,
                  progress: bool = True, subset: np.ndarray | None = None) -> tuple[dict, dict[str, dict], list[str]] | tuple:
    """Overall and per-category rows for two point sets; Chamfer matrices computed once, sliced.

    Returns ``(overall, categories, unmatched)``; ``unmatched`` lists sample categories with no
    reference shapes (they count in the overall row only). With ``subset`` (a ``(len(gen),)``
    bool mask, e.g. the valid samples) a fourth value: the overall row of those samples alone
    against the same reference (None when the mask selects none), from the same matrices.
    """
    if len(gen) == 0:
        raise ValueError("no generated mesh could be sampled (see invalid_samples)")
    if len(ref) == 0:
        raise ValueError("no reference mesh could be sampled")
    d_gr = chamfer_matrix(gen.points, ref.points, device, tile_bytes, progress, "chamfer gen x ref")
    d_gg = chamfer_matrix(gen.points, None, device, tile_bytes, progress, "chamfer gen x gen")
    d_rr = chamfer_matrix(ref.points, None, device, tile_bytes, progress, "chamfer ref x ref")
    overall = _row(metrics_from_distances(d_gr, d_gg, d_rr), gen, ref)
    selected = None
    if subset is not None and subset.any():
        selected = _row(metrics_from_distances(d_gr[subset], d_gg[np.ix_(subset, subset)], d_rr), gen.subset(subset), ref)
    gen_cats = np.asarray(gen.categories, dtype=object)
    ref_cats = np.asarray(ref.categories, dtype=object)
    categories, unmatched = {}, []
    for cat in sorted(set(gen.categories)):
        g = gen_cats == cat
        r = ref_cats == cat
        if not r.any():
            unmatched.append(cat)
            continue
        sub = metrics_from_distances(d_gr[np.ix_(g, r)], d_gg[np.ix_(g, g)], d_rr[np.ix_(r, r)])
        categories[cat] = _row(sub, gen.subset(g), ref.subset(r))
    if subset is not None:
        return overall, categories, unmatched, selected
    return overall, categories, unmatched


def sample_structures(samples: str | Path, items, levels: int = 128) -> dict[str, dict]:
    """Each generated mesh's structure (:func:`meshgpt_data.mesh.structure.soup_structure`), by key.

    ``sample`` records it in ``manifest.jsonl`` from the decoded faces, before welding and the
    close-vertex merge drop faces: read from there (any ``manifest.jsonl`` under ``samples``,
    files named relative to its folder). Meshes no manifest describes are checked as read
    (``ended`` unknown) on a grid of ``levels`` bins (the reference's: it sets the merge
    radius). ``items``: :data:`ShapeItem` of :func:`sample_items`.
    """
    from meshgpt_data.mesh.structure import soup_structure

    samples = Path(samples)
    recorded = {}
    for manifest in sorted(samples.rglob("manifest.jsonl")):
        base = manifest.parent.relative_to(samples)
        for line in manifest.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict) and isinstance(rec.get("structure"), dict) and "file" in rec:
                recorded[(base / rec["file"]).as_posix()] = rec["structure"]
    out = {}
    for item in items:
        key = item[0]
        if key in recorded:
            out[key] = recorded[key]
        elif len(item) == 4:
            v, f = np.asarray(item[2], np.float64), np.asarray(item[3], np.int64)
            out[key] = soup_structure(v[f] if len(f) else np.zeros((0, 3, 3)), ended=None, levels=levels)
    return out


def reference_structures(items, levels: int = 128) -> list[dict]:
    """The structure of every reference mesh (:data:`ShapeItem`, on a grid of ``levels``), as
    sequences that ended."""
    from meshgpt_data.mesh.structure import soup_structure

    return [soup_structure(np.asarray(v, np.float64)[np.asarray(f, np.int64)], ended=True, levels=levels)
            for _, _, v, f in (i for i in items if len(i) == 4)]


def evaluate_generation(samples: str | Path, reference: str | Path, split: str | None = "test",
                        category: Sequence[str] | None = None, points: int = NUM_POINTS,
                        normalization: str = "longest-side", up_axis: str = "z", seed: int = 0,
                        device: str = "cpu", tile_bytes: int | None = None, progress: bool = True) -> GenerationReport:
    """MMD, COV, 1-NNA and compactness of a folder of generated meshes against a tokenized dataset.

    Samples in a subfolder take its name as their category (e.g. ``samples/chair/*.obj``); samples
    directly in ``samples`` take the reference's category when the selection has exactly one,
    else ``unassigned`` (overall row only). See the module docstring for definitions.
    """
    resolve_device(device)  # a bad device fails now, not after sampling every shape
    ref_items = list(dataset_items(reference, split, category))
    ref_categories = sorted({item[1] for item in ref_items})
    default = ref_categories[0] if len(ref_categories) == 1 else UNASSIGNED
    # a subfolder named by synset id counts as that category's name
    synsets = {item[0].split("/", 1)[0]: item[1] for item in ref_items if "/" in item[0]}
    gen_items = [(k, synsets.get(c, c), *rest) for k, c, *rest in sample_items(samples, up_axis, default)]
    from meshgpt_data.formats.tokenized import TokenizedDataset
    from meshgpt_data.mesh.structure import summarize

    levels = TokenizedDataset(reference).levels
    structures = sample_structures(samples, gen_items, levels)
    gen = build_point_set(gen_items, points, normalization, seed, progress, "sampling generated")
    ref = build_point_set(ref_items, points, normalization, seed, progress, "sampling reference")
    valid = np.array([bool(structures.get(k, {}).get("valid")) for k in gen.keys], dtype=bool)
    overall, categories, unmatched, valid_row = evaluate_sets(gen, ref, device, tile_bytes, progress, subset=valid)
    unsampled = [structures[i["key"]] for i in gen.invalid if i["key"] in structures]
    structure = {
        # every generated mesh, including those that could not be sampled into points
        "generated": summarize([structures[k] for k in gen.keys if k in structures] + unsampled),
        "reference": summarize(reference_structures(ref_items, levels)),
    }
    overall = {**overall, "valid_share": structure["generated"]["valid_share"], "valid": valid_row,
               "structure": structure}
    settings = {
        "samples": str(samples), "reference": str(reference), "split": split or "all",
        "category": list(category) if category else None, "points": points, "normalization": normalization,
        "up_axis": up_axis, "seed": seed, "device": str(resolve_device(device)),
        "distance": "chamfer (mean squared nearest-neighbour distance, both directions summed)",
        "units": {"mmd": "x 1e3", "cov": "%", "1nna": "%"},
    }
    return GenerationReport(overall, categories, settings, gen.invalid, unmatched)


def markdown_table(report: GenerationReport, method: str = "MeshGPT") -> str:
    """The report as rows in the layout of the paper's Table 1 (FID/KID come from ``evaluate fid``)."""
    lines = [
        "| Class | Method | COV ↑ | MMD ↓ | 1-NNA | FID ↓ | KID ↓ | \\|V\\| | \\|F\\| |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]

    def line(name: str, row: dict) -> str:
        return (f"| {name} | {method} | {row['cov']:.2f} | {row['mmd']:.2f} | {row['1nna']:.2f} | – | – | "
                f"{row['mean_vertices']:.0f} | {row['mean_faces']:.0f} |")

    for cat, row in report.categories.items():
        lines.append(line(cat.capitalize(), row))
    only = next(iter(report.categories.values())) if len(report.categories) == 1 else None
    if only is None or (only["generated"], only["reference"]) != (report.overall["generated"], report.overall["reference"]):
        lines.append(line("All", report.overall))  # unless it repeats the one category's row
    valid_row = report.overall.get("valid")
    if valid_row is not None:
        lines.append(line("All, valid samples only", valid_row))
    s = report.settings
    lines += [
        "",
        f"MMD x 10^3, Chamfer distance on {s['points']} surface points, normalisation {s['normalization']}, "
        f"reference split {s['split']}, seed {s['seed']}; {report.overall['generated']} generated vs "
        f"{report.overall['reference']} reference shapes"
        + (f"; {len(report.invalid_samples)} generated meshes could not be sampled and are left out" if report.invalid_samples else "")
        + ". FID/KID: `meshgpt-model evaluate fid`.",
    ]
    structure = report.overall.get("structure")
    if structure:
        g, r = structure["generated"], structure["reference"]

        def median(summary: dict, key: str, fmt: str) -> str:
            q = summary.get(key)
            return fmt.format(q["median"]) if q else "–"

        failed = ", ".join(f"{k} {v}" for k, v in g["reasons"].items() if v) or "none"
        lines += [
            "",
            f"Valid (ended with END, >= 4 faces, no face repeating a vertex, no duplicate face, >= 80 % of edge uses "
            f"on two-face edges after the 1 % close-vertex merge): {g['valid']} of {g['meshes']} generated "
            f"({100 * g['valid_share']:.1f} %; failed: {failed}), {r['valid']} of {r['meshes']} reference. "
            f"Median edge uses on two-face edges: generated {median(g, 'manifold_edge_share', '{:.2f}')}, reference "
            f"{median(r, 'manifold_edge_share', '{:.2f}')}; vertices per face: generated "
            f"{median(g, 'vertices_per_face', '{:.2f}')}, reference {median(r, 'vertices_per_face', '{:.2f}')}.",
        ]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- novelty


def novelty(samples: str | Path, train: str | Path, out: str | Path, k: int = 3, split: str | None = "train",
            category: Sequence[str] | None = None, points: int = NUM_POINTS, up_axis: str = "z", seed: int = 0,
            device: str = "cpu", tile_bytes: int | None = None, strips: bool = True, strip_size: int = 256,
            progress: bool = True, candidates: int = 0) -> dict:
    """Shape novelty (paper Sec. 4.3): each sample's ``k`` nearest training shapes by Chamfer distance.

    Both sets are normalised per axis into [0,1]^3. Writes ``out/novelty.json`` (settings, per sample
    its nearest shapes and distances, percentiles of the nearest distance), ``out/novelty_hist.png``
    (histogram of nearest distances) and, unless ``strips`` is False, ``out/strips/<sample path>.png``
    (e.g. ``strips/chair/s1.obj.png``):
    the sample beside its neighbours (rendered by Blender, shapes shown at their own aspect).
    ``candidates`` > 0 searches the neighbours in two stages (:func:`nearest_references`).
    Returns the JSON object.
    """
    out = Path(out)
    resolve_device(device)
    ref_items = list(dataset_items(train, split, category))
    gen_items = list(sample_items(samples, up_axis))
    gen = build_point_set(gen_items, points, "per-axis", seed, progress, "sampling generated")
    ref = build_point_set(ref_items, points, "per-axis", seed, progress, "sampling train")
    if len(gen) == 0:
        raise ValueError("no generated mesh could be sampled")
    if len(ref) == 0:
        raise ValueError("no training mesh could be sampled")
    k = min(k, len(ref))
    dist, order = nearest_references(gen.points, ref.points, k, candidates, device=device, tile_bytes=tile_bytes,
                                     progress=progress, label="chamfer gen x train")
    records = []
    for i, key in enumerate(gen.keys):
        records.append({
            "sample": key,
            "nearest": [{"id": ref.keys[j], "category": ref.categories[j], "chamfer": float(c)}
                        for j, c in zip(order[i], dist[i])],
        })
    nearest = dist[:, 0]
    summary = {f"p{q}": float(np.percentile(nearest, q)) for q in (5, 25, 50, 75, 95)}
    summary.update(mean=float(nearest.mean()), min=float(nearest.min()), max=float(nearest.max()))
    result = {
        "settings": {"samples": str(samples), "train": str(train), "split": split or "all",
                     "category": list(category) if category else None, "k": k, "points": points,
                     "candidates": candidates,
                     "normalization": "per-axis [0,1]^3", "up_axis": up_axis, "seed": seed,
                     "distance": "chamfer (mean squared nearest-neighbour distance, both directions summed)"},
        "nearest_chamfer": summary,
        "samples": records,
        "invalid_samples": gen.invalid,
        "invalid_train": ref.invalid,
        "train_shapes": len(ref),
    }
    out.mkdir(parents=True, exist_ok=True)
    # the distances first: a rendering failure must not throw them away
    tmp = out / "novelty.json.tmp"
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(out / "novelty.json")
    _plot_histogram(nearest, summary, out / "novelty_hist.png", len(ref))
    if strips:
        shapes = {item[0]: item for item in gen_items if len(item) == 4}
        train_shapes = {item[0]: item for item in ref_items if len(item) == 4}
        _write_strips(records, shapes, train_shapes, out / "strips", strip_size, progress)
    return result


def _plot_histogram(nearest: np.ndarray, summary: dict, path: Path, n_train: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    bins = max(10, min(50, int(math.sqrt(len(nearest))) * 2))
    ax.hist(nearest, bins=bins, color="#4a78b5", edgecolor="white")
    ax.axvline(summary["p50"], color="#c0392b", linestyle="--", label=f"median {summary['p50']:.4f}")
    ax.set_xlabel("Chamfer distance to the nearest training shape ([0,1]³)")
    ax.set_ylabel("generated shapes")
    ax.set_title(f"Shape novelty: {len(nearest)} samples vs {n_train} training shapes")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _write_strips(records, shapes, train_shapes, folder: Path, size: int, progress: bool) -> None:
    from meshgpt_data.blender.grid import render_grid
    from meshgpt_data.mesh.geometry import to_canonical_frame

    with _progress(progress) as bar:
        task = bar.add_task("novelty strips", total=len(records))
        for rec in records:
            _, _, v, f = shapes[rec["sample"]]
            row = [(to_canonical_frame(v, "z"), f, "sample")]
            for rank, nb in enumerate(rec["nearest"], 1):
                _, _, tv, tf = train_shapes[nb["id"]]
                row.append((to_canonical_frame(tv, "z"), tf, f"#{rank} CD {nb['chamfer']:.4f}"))
            titles = [Path(rec["sample"]).name] + [nb["id"].split("/")[-1][:12] for nb in rec["nearest"]]
            target = folder / (rec["sample"] + ".png")  # a.obj and a.ply must not share a strip
            render_grid([row], target, cell_size=size, titles=titles)
            bar.advance(task)


# --------------------------------------------------------------------------- helpers


def _progress(enabled: bool):
    """A bar on a terminal, a line every 30 s in a log (:func:`~meshgpt_data.console.progress.task_progress`)."""
    from meshgpt_data.console.progress import task_progress

    return task_progress(enabled)
