"""Array functions for triangle meshes: validation, cleaning and the canonical frame.

Every function takes and returns plain arrays, ``vertices : (V, 3) float`` and
``faces : (F, 3) int``, and is vectorised (no Python loops over faces). These are the cleaning
steps that run before Blender sees a mesh and after each decimated variant comes back, so the
dataset has one definition of "a clean mesh".
"""

from __future__ import annotations

import numpy as np

#: Cyclic axis permutations that make the given source axis vertical (z). A cyclic permutation of
#: the axes is a proper rotation (determinant +1), so face winding survives it; ShapeNet is Y-up
#: and PolyGen / the official MeshGPT code use ``vertices[:, [2, 0, 1]]``.
UP_AXIS_PERMUTATIONS: dict[str, tuple[int, int, int]] = {
    "x": (1, 2, 0),
    "y": (2, 0, 1),
    "z": (0, 1, 2),
}


class GeometryError(ValueError):
    """A mesh that cannot be used; ``reason`` is a rejection code, the message a human detail."""

    def __init__(self, reason: str, detail: str):
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


def validate(vertices: np.ndarray, faces: np.ndarray) -> None:
    """Raise :class:`GeometryError` unless the arrays describe a usable triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    """
    if faces.ndim != 2 or faces.shape[0] == 0:
        raise GeometryError("empty", "the mesh has no faces")
    if vertices.ndim != 2 or vertices.shape[1] != 3 or vertices.shape[0] == 0:
        raise GeometryError("empty", "the mesh has no vertices")
    if faces.shape[1] != 3:
        raise GeometryError("invalid_geometry", f"faces have {faces.shape[1]} corners, expected 3")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise GeometryError(
            "invalid_geometry",
            f"face index out of range: indices span {int(faces.min())}..{int(faces.max())} "
            f"but there are {len(vertices)} vertices",
        )
    used = np.unique(faces)
    bad = ~np.isfinite(vertices[used]).all(axis=1)
    if bad.any():
        raise GeometryError(
            "invalid_geometry", f"{int(bad.sum())} referenced vertices have NaN or Inf coordinates"
        )


def remove_unreferenced_vertices(
    vertices: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Drop vertices no face uses; keeps the relative order of the rest.

    Returns ``vertices : (V', 3)`` and ``faces : (F, 3)`` re-indexed, same dtypes.
    """
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    remap = np.cumsum(used) - 1
    return vertices[used], remap[faces].astype(faces.dtype, copy=False)


def weld_vertices(
    vertices: np.ndarray, faces: np.ndarray, tolerance: float
) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices whose coordinates agree to within ``tolerance`` (absolute units).

    ShapeNet splits vertices along UV and normal seams; nothing dissolves on a triangle soup, so
    this runs before decimation. Coordinates are snapped to a grid of pitch ``tolerance`` to find
    groups (``tolerance == 0`` merges exactly equal coordinates only); each group keeps the
    coordinates of its first vertex, so no vertex moves. Vertex order follows first occurrence.

    Returns ``vertices : (V', 3)`` and ``faces : (F, 3)`` re-indexed.
    """
    keys = vertices if tolerance <= 0 else np.round(vertices / tolerance)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    # np.unique sorts its groups; renumber them by first occurrence to keep the input's order.
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return vertices[first[order]], rank[inverse][faces].astype(faces.dtype, copy=False)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Triangle areas, ``(F,) float``."""
    tri = vertices[faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def remove_degenerate_faces(
    vertices: np.ndarray, faces: np.ndarray, min_area: float = 0.0
) -> np.ndarray:
    """Faces with three distinct vertex indices and area above ``min_area``, ``(F', 3) int``."""
    distinct = (
        (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    )
    keep = distinct & (face_areas(vertices, faces) > min_area)
    return faces[keep]


def remove_duplicate_faces(faces: np.ndarray) -> np.ndarray:
    """Keep the first face of every vertex set, whatever its winding, ``(F', 3) int``.

    Two faces over the same three vertices (double-sided geometry, repeated triangles) are the
    same triangle for MeshGPT's sequence, and Blender's limited dissolve can crash on them.
    """
    if len(faces) == 0:
        return faces
    _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    return faces[np.sort(first)]


def clean_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    weld_tolerance: float = 0.0,
    min_area: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Weld, then drop degenerate faces, duplicate faces and unreferenced vertices.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    weld_tolerance : absolute distance under which vertices merge (0: exact duplicates only).
    min_area : faces of this area or less count as degenerate.

    Returns the cleaned ``vertices : (V', 3)`` (same dtype) and ``faces : (F', 3) int64``; ``F'``
    may be 0.
    """
    faces = np.asarray(faces, dtype=np.int64)
    vertices, faces = weld_vertices(vertices, faces, weld_tolerance)
    faces = remove_degenerate_faces(vertices, faces, min_area)
    faces = remove_duplicate_faces(faces)
    return remove_unreferenced_vertices(vertices, faces)


def make_winding_consistent(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
    """Reverse faces so that neighbours across every manifold edge agree in winding.

    Two faces sharing an edge (and no third face shares it) are consistently wound when they
    traverse it in opposite directions. Within each patch of faces connected through such edges,
    the winding that covers more area wins (ties: that of the patch's first face) and the faces
    wound the other way are reversed; a consistently wound mesh is returned unchanged, and
    separate patches (double-sided copies, parts meeting only at non-manifold edges) keep their
    own windings. A non-orientable patch (Moebius-like) has no consistent winding and is left as
    it is. Vectorised: connected components of the orientation double cover (scipy).

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int, without degenerate faces.

    Returns ``faces : (F, 3)`` (same dtype; a reversed ``(a, b, c)`` becomes ``(a, c, b)``) and the
    number of faces reversed.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    faces = np.asarray(faces)
    n_faces = len(faces)
    if n_faces < 2:
        return faces, 0
    directed = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).astype(np.int64)  # (3F, 2)
    owner = np.repeat(np.arange(n_faces), 3)
    forward = directed[:, 0] < directed[:, 1]
    low, high = directed.min(axis=1), directed.max(axis=1)
    key = low * (int(directed.max()) + 1) + high
    order = np.argsort(key, kind="stable")
    key = key[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    counts = np.diff(np.r_[starts, len(key)])
    first = starts[counts == 2]  # manifold edges: exactly two face corners use them
    a, b = order[first], order[first + 1]
    fa, fb = owner[a], owner[b]
    consistent = forward[a] != forward[b]
    # Node f is face f as wound, node F + f the same face reversed. A consistent edge links
    # f-g and F+f-F+g, an inconsistent one f-F+g and F+f-g: in an orientable patch the faces
    # whose "as wound" node shares a component already agree with one another.
    rows = np.r_[fa, fa + n_faces]
    cols = np.r_[np.where(consistent, fb, fb + n_faces), np.where(consistent, fb + n_faces, fb)]
    graph = coo_matrix(
        (np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(2 * n_faces, 2 * n_faces)
    )
    n_labels, labels = connected_components(graph, directed=False)
    as_wound, reversed_ = labels[:n_faces], labels[n_faces:]
    patch = np.minimum(as_wound, reversed_)
    side = as_wound == patch  # which of the patch's two windings this face has now
    area = face_areas(vertices, faces)
    area_low = np.bincount(patch, weights=np.where(side, area, 0.0), minlength=n_labels)
    area_high = np.bincount(patch, weights=np.where(side, 0.0, area), minlength=n_labels)
    first_face = np.full(n_labels, n_faces)
    np.minimum.at(first_face, patch, np.arange(n_faces))
    first_side = np.zeros(n_labels, dtype=bool)
    seen = first_face < n_faces
    first_side[seen] = side[first_face[seen]]
    keep_low = np.where(area_low != area_high, area_low > area_high, first_side)
    flip = (as_wound != reversed_) & (side != keep_low[patch])
    if not flip.any():
        return faces, 0
    out = faces.copy()
    out[flip] = out[flip][:, [0, 2, 1]]
    return out, int(flip.sum())


def to_canonical_frame(vertices: np.ndarray, up_axis: str = "y") -> np.ndarray:
    """Rotate ``up_axis`` onto z, centre the bounding box at the origin, scale its longest side to 1.

    Parameters
    ----------
    vertices : (V, 3) float
    up_axis : "x", "y" or "z", the source's vertical axis (ShapeNet: "y").

    Returns ``(V, 3) float64``. Raises :class:`GeometryError` for a mesh of zero extent.
    """
    try:
        perm = UP_AXIS_PERMUTATIONS[up_axis]
    except KeyError:
        raise ValueError(f"up_axis must be one of x, y, z, not {up_axis!r}") from None
    v = np.asarray(vertices, dtype=np.float64)[:, perm]
    lo, hi = v.min(axis=0), v.max(axis=0)
    extent = float((hi - lo).max())
    if not np.isfinite(extent) or extent <= 0.0:
        raise GeometryError("invalid_geometry", "the mesh has zero extent (all vertices coincide)")
    return (v - (lo + hi) / 2.0) / extent


def mesh_digest(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """A content key for ``(vertices, faces)``: equal arrays give equal keys."""
    import hashlib

    h = hashlib.blake2b(digest_size=16)
    h.update(np.ascontiguousarray(vertices).tobytes())
    h.update(np.ascontiguousarray(faces).tobytes())
    return h.digest()


def merge_close_vertices(
    vertices: np.ndarray, faces: np.ndarray, distance: float
) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than ``distance`` (absolute units), as MeshLab's "Merge Close
    Vertices" does: in index order, each vertex not yet merged keeps its position and absorbs
    every unmerged vertex within ``distance`` of it (not transitively, so a chain of close
    vertices does not collapse into one). ``distance <= 0`` returns the input unchanged.

    Distances are taken in blocks of all pairs, O(V^2) time and O(1024 V) memory: meant for
    decoded meshes (at most a few thousand corners), not for raw scans.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int

    Returns ``vertices : (V', 3)`` (the kept ones, in order) and ``faces : (F, 3)`` re-indexed;
    faces may become degenerate (run :func:`clean_mesh` after).
    """
    v = np.asarray(vertices)
    faces = np.asarray(faces, dtype=np.int64)
    n = len(v)
    if distance <= 0 or n == 0:
        return v, faces
    near: list[np.ndarray] = []
    for start in range(0, n, 1024):
        block = v[start : start + 1024].astype(np.float64)  # (b, 3)
        d2 = ((block[:, None, :] - v[None, :, :]) ** 2).sum(-1)  # (b, V)
        rows, cols = np.nonzero(d2 <= distance * distance)
        near.extend(np.split(cols, np.searchsorted(rows, np.arange(1, len(block)))))
    target = np.full(n, -1, dtype=np.int64)
    for i in range(n):
        if target[i] < 0:
            group = near[i][target[near[i]] < 0]  # i itself included
            target[group] = i
    keep = np.flatnonzero(target == np.arange(n))
    rank = np.full(n, -1, dtype=np.int64)
    rank[keep] = np.arange(len(keep))
    return v[keep], rank[target][faces]
