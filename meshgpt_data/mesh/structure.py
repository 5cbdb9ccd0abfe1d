"""What tells a generated mesh from a triangle soup: its structure, checked face by face.

Point-cloud metrics (MMD, COV, 1-NNA) only see where the surface is: a soup of disconnected
triangles scattered over the right volume scores well on them. A mesh is *valid* here when

1. it was decoded from a sequence that ended with END (``ended``; unknown counts as ended),
2. it has at least :data:`MIN_FACES` faces,
3. its decoded faces, welded where corners are equal, hold no face that repeats a vertex and no
   duplicate face (two faces over the same three vertices),
4. after the authors' close-vertex merge (vertices within :func:`merge_fraction` of the
   bounding-box diagonal merge, MeshLab-style, as ``sample`` does), at least
   :data:`MIN_MANIFOLD_EDGE_SHARE` of its edge uses lie on edges shared by exactly two faces.

The merge radius is a number of grid bins: the authors' 1 % of the diagonal at 128 levels
(about two bins on a unit shape), the same number of bins at any other level count, so a
one-bin crack closes at 32 levels as it does at 128.

A mesh is *valid after cleanup* (``valid_cleaned``) when it passes the same checks after the
authors' post-processing instead: close vertices merged, faces that repeat a vertex and
duplicate faces removed (MeshLab), then at least :data:`MIN_FACES` faces and the edge share of
step 4. Strict validity is the target; the cleaned figure is what the authors' inference scores.

Zero-area faces (three distinct vertices on a line) do not make a mesh invalid: real data has
them after 7-bit snapping. Faces that collapse only under the merge (thin slivers) are dropped
before the edge count, not counted as faults: the merge is post-processing, the faults of step 3
are the model's.

The same function scores generated meshes, the reference split (the positive control: real
shapes score ~100 % of edge uses on two-face edges) and random soups (the negative control: 0 %).
All inputs are triangle soups ``(F, 3, 3)`` float: every face's three corner positions.
"""

from __future__ import annotations

import numpy as np

from .geometry import clean_mesh, merge_close_vertices
from .quantize import dequantize

#: Fewest faces of a valid mesh.
MIN_FACES = 4
#: Close-vertex merge distance at :data:`REFERENCE_LEVELS`, as a fraction of the bounding-box
#: diagonal (the authors' 1 %); :func:`merge_fraction` scales it to other grids.
MERGE_FRACTION = 0.01
#: The grid :data:`MERGE_FRACTION` is stated for (the paper's 7-bit coordinates).
REFERENCE_LEVELS = 128
#: Least share of edge uses on edges shared by exactly two faces, after the merge.
MIN_MANIFOLD_EDGE_SHARE = 0.8
#: The checks, in the order a mesh fails them (``reason`` of an invalid mesh).
REASONS = ("not_ended", "too_few_faces", "repeated_vertex", "duplicate_face", "not_manifold")


def merge_fraction(levels: int = REFERENCE_LEVELS, fraction: float = MERGE_FRACTION) -> float:
    """The close-vertex merge distance for a grid of ``levels`` bins per axis, as a fraction of
    the bounding-box diagonal: ``fraction`` (stated at :data:`REFERENCE_LEVELS`) times
    ``REFERENCE_LEVELS / levels``, the same number of bins on every grid (about 2.2 bins for a
    cube-like unit shape at the default)."""
    if levels < 2:
        raise ValueError(f"levels must be at least 2, not {levels}")
    if fraction < 0:
        raise ValueError(f"the merge distance is a fraction of the bounding-box diagonal, >= 0, not {fraction}")
    return fraction * REFERENCE_LEVELS / levels


def weld_soup(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weld equal corner positions: ``(F, 3, 3)`` float -> vertices ``(V, 3)`` float64, faces
    ``(F, 3)`` int64 (every face kept, in order)."""
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 3)
    if len(c) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    vertices, inverse = np.unique(c, axis=0, return_inverse=True)
    return vertices, inverse.reshape(-1, 3).astype(np.int64)


def soup_to_mesh(
    coordinates: np.ndarray, levels: int, merge_distance: float = MERGE_FRACTION
) -> tuple[np.ndarray, np.ndarray]:
    """Decoded faces ``(F, 9)`` int bins -> welded mesh: vertices ``(V, 3)`` float (bin centres),
    faces ``(F', 3)``. Equal bins merge, then vertices closer than ``merge_distance`` x the
    bounding-box diagonal at 128 levels, as many bins on this grid
    (:func:`merge_fraction`,
    :func:`~meshgpt_data.mesh.geometry.merge_close_vertices`; 0: equal bins only), then degenerate
    and duplicate faces are dropped."""
    if merge_distance < 0:
        raise ValueError(f"merge_distance is a fraction of the bounding-box diagonal, >= 0, not {merge_distance}")
    fraction = merge_fraction(levels, merge_distance)
    corners = dequantize(coordinates.reshape(-1, 3).astype(np.int64), levels).astype(np.float64)
    faces = np.arange(len(corners)).reshape(-1, 3)
    vertices, faces = clean_mesh(corners, faces, weld_tolerance=0.0, min_area=0.0)
    if merge_distance > 0 and len(vertices):
        diagonal = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
        vertices, faces = merge_close_vertices(vertices, faces, fraction * diagonal)
        vertices, faces = clean_mesh(vertices, faces, weld_tolerance=0.0, min_area=0.0)
    return vertices, faces


def repeated_vertex_faces(faces: np.ndarray) -> np.ndarray:
    """``(F,)`` bool: faces whose three corners are not three distinct vertices."""
    f = np.asarray(faces)
    return (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])


def duplicate_faces(faces: np.ndarray) -> np.ndarray:
    """``(F,)`` bool: faces over the same vertex set as an earlier face (any winding)."""
    f = np.asarray(faces)
    if len(f) == 0:
        return np.zeros(0, bool)
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    dup = np.ones(len(f), bool)
    dup[first] = False
    return dup


def manifold_edge_share(faces: np.ndarray) -> float:
    """Share of the ``3F`` edge uses of ``faces (F, 3)`` whose undirected edge is used by exactly
    two faces (1.0 for a closed manifold surface, 0.0 for disconnected triangles); 0.0 for no
    faces."""
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return 0.0
    edges = np.sort(np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1).reshape(-1, 2), axis=1)
    _, inverse, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    return float((counts[inverse.reshape(-1)] == 2).mean())


def soup_structure(corners: np.ndarray, ended: bool | None = True, levels: int = REFERENCE_LEVELS,
                   merge: float = MERGE_FRACTION) -> dict:
    """The structural figures of one decoded mesh (see the module docstring).

    corners : (F, 3, 3) float, every face's corner positions as decoded (any units).
    ended : whether its sequence ended with END (None: unknown, e.g. a mesh from elsewhere).
    levels : the grid the corners were decoded on (bins per axis); the merge radius is
        ``merge`` at 128 levels, the same number of bins on this grid (:func:`merge_fraction`).
    merge : 0 merges equal positions only.

    Returns ``{"faces", "repeated_vertex_faces", "duplicate_faces", "merged_faces",
    "merged_vertices", "vertices_per_face", "manifold_edge_share", "ended", "valid", "reason",
    "valid_cleaned"}``; ``merged_*`` count the mesh after the merge, ``reason`` is the first
    failed check (None when valid), ``valid_cleaned`` the verdict after the authors' cleanup.
    """
    fraction = merge_fraction(levels, merge)
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 3, 3)
    vertices, faces = weld_soup(c)
    repeated = repeated_vertex_faces(faces)
    duplicate = duplicate_faces(faces) & ~repeated
    keep = faces[~repeated & ~duplicate]
    share, merged_v, merged_f = 0.0, 0, 0
    if len(keep):
        used = np.unique(keep)
        diagonal = float(np.linalg.norm(vertices[used].max(0) - vertices[used].min(0)))
        v, f = merge_close_vertices(vertices, keep, fraction * diagonal)
        f = f[~repeated_vertex_faces(f)]
        f = f[~duplicate_faces(f)]
        share, merged_f, merged_v = manifold_edge_share(f), len(f), len(np.unique(f))
    checks = {
        "not_ended": ended is False,
        "too_few_faces": len(c) < MIN_FACES,
        "repeated_vertex": bool(repeated.any()),
        "duplicate_face": bool(duplicate.any()),
        "not_manifold": share < MIN_MANIFOLD_EDGE_SHARE,
    }
    reason = next((r for r in REASONS if checks[r]), None)
    return {
        "faces": int(len(c)),
        "repeated_vertex_faces": int(repeated.sum()),
        "duplicate_faces": int(duplicate.sum()),
        "merged_faces": int(merged_f),
        "merged_vertices": int(merged_v),
        "vertices_per_face": merged_v / merged_f if merged_f else None,
        "manifold_edge_share": share,
        "ended": ended,
        "valid": reason is None,
        "reason": reason,
        # the authors' cleanup removes the faults of step 3 and the merge's collapsed faces
        "valid_cleaned": bool(ended is not False and merged_f >= MIN_FACES and share >= MIN_MANIFOLD_EDGE_SHARE),
    }


def summarize(records: list[dict]) -> dict:
    """Figures over many :func:`soup_structure` records: the valid share, the failure reasons,
    and the distribution (10th percentile, median, 90th percentile) of the manifold edge share,
    vertices per face and faces."""
    n = len(records)

    def quantiles(key: str) -> dict | None:
        values = np.array([r[key] for r in records if r.get(key) is not None], dtype=np.float64)
        if not len(values):
            return None
        p10, p50, p90 = np.percentile(values, [10, 50, 90])
        return {"p10": float(p10), "median": float(p50), "p90": float(p90)}

    return {
        "meshes": n,
        "valid": int(sum(r["valid"] for r in records)),
        "valid_share": float(np.mean([r["valid"] for r in records])) if n else 0.0,
        # None where a record predates the cleaned verdict
        "valid_share_cleaned": (float(np.mean([r["valid_cleaned"] for r in records])) if n else 0.0)
        if all("valid_cleaned" in r for r in records) else None,
        "reasons": {reason: int(sum(r["reason"] == reason for r in records)) for reason in REASONS},
        "manifold_edge_share": quantiles("manifold_edge_share"),
        "vertices_per_face": quantiles("vertices_per_face"),
        "faces": quantiles("faces"),
    }
