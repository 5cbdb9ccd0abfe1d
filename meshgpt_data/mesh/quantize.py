"""Discretization and canonical ordering of triangle meshes, the one definition MeshGPT data uses.

MeshGPT (Siddiqui et al., CVPR 2024) feeds a transformer with a mesh as a sequence of faces, each
face three vertices, each vertex three coordinates quantized to 7 bits. The sequence is only
well defined once the mesh is in a canonical form; this module is that form, used by the tokenize
stage and by the training loader (which augments, then calls :func:`quantize_mesh` again).

* :func:`discretize` / :func:`dequantize`: uniform bins over the canonical frame (bounding box
  centred at the origin, longest side 1), ``q = clip(floor((v + 0.5) * levels), 0, levels - 1)``
  and bin centres ``(q + 0.5) / levels - 0.5``. (The official code's ``round(clip(v + 0.5, 0, 1)
  * 128)`` has 129 levels.)
* :func:`order_mesh`: merge coincident vertices, drop degenerate and duplicate faces and unused
  vertices, sort vertices by (z, y, x), rotate each face so that its smallest index comes first
  (a rotation keeps the winding; sorting the three indices would flip half the faces), and order
  faces by their sorted index triple, PolyGen's convention as MeshGPT adopts it.
* :func:`face_adjacency` / :func:`adjacency_csr`: the face graph MeshGPT's graph-convolution
  encoder runs on, found by sorting edges (O(E log E)) instead of comparing every face with every
  face.

Everything is vectorised numpy: each step sorts one packed integer key per vertex, face, edge or
pair (dense vertex sets use a presence table instead), so run time grows as n log n with small
constants.

The result of :func:`order_mesh` depends only on the mesh, not on how its arrays happen to be
laid out: permuting the input vertices or faces, or rotating a face's indices cyclically, gives
identical output arrays. The one choice that input order cannot settle, which of two opposite
windings over the same three vertices to keep, follows :data:`WINDING_TIE_RULE`.
"""

from __future__ import annotations

import numpy as np

#: 7-bit coordinates, as in the paper.
DEFAULT_LEVELS = 128

#: The largest ``levels`` :func:`discretize` accepts (coordinates are stored as uint16).
MAX_LEVELS = 1 << 16

#: How :func:`order_mesh` chooses between duplicate faces of opposite winding.
WINDING_TIE_RULE = (
    "When faces over the same three vertices occur with both windings, the face kept is the one "
    "whose rotated triple (smallest index first) is lexicographically smallest, i.e. the winding "
    "in which the canonical vertex indices ascend: (a, b, c) over (a, c, b) for a < b < c. "
    "Faces over the same vertices with the same winding are identical after rotation, so the "
    "choice never depends on input order."
)

_INT64_LIMIT = 1 << 62  # packed keys stay below this (headroom for the winding bit)
_INT32_LIMIT = 1 << 31
#: Rank vertices with a presence table instead of a sort when there are at most this many
#: coordinate cells in their bounding box per vertex (measured break-even: about 14).
_TABLE_RATIO = 8


# --------------------------------------------------------------------------------------------
# Discretization
# --------------------------------------------------------------------------------------------


def _check_levels(levels) -> int:
    if isinstance(levels, (bool, np.bool_)) or not isinstance(levels, (int, np.integer)):
        raise ValueError(f"levels must be an integer, not {levels!r}")
    levels = int(levels)
    if not 1 <= levels <= MAX_LEVELS:
        raise ValueError(f"levels must be in 1..{MAX_LEVELS}, not {levels}")
    return levels


def _coordinate_dtype(levels: int) -> np.dtype:
    return np.dtype(np.uint8) if levels <= 256 else np.dtype(np.uint16)


def _as_points(array, name: str) -> np.ndarray:
    """``array`` as a ``(N, 3)`` array; an empty sequence counts as ``(0, 3)``."""
    array = np.asarray(array)
    if array.size == 0 and array.ndim < 2:
        return array.reshape(0, 3)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {array.shape}")
    return array


def discretize(vertices, levels: int = DEFAULT_LEVELS) -> np.ndarray:
    """Quantize canonical-frame coordinates to ``levels`` uniform bins per axis.

    ``q = clip(floor((v + 0.5) * levels), 0, levels - 1)``: the canonical frame's box
    ``[-0.5, 0.5]`` splits into ``levels`` equal bins; ``0.5`` itself falls in the top bin and
    anything outside the box is clipped into the nearest edge bin. Arithmetic is float64 whatever
    the input precision, so float32 and float64 copies of the same values give the same bins.

    Parameters
    ----------
    vertices : (V, 3) float
        Coordinates in the canonical frame (bounding box centred at the origin, longest side 1).
    levels : int
        Bins per axis, 1..65536 (default 128, 7 bits).

    Returns
    -------
    q : (V, 3) uint8 if ``levels <= 256`` else uint16
        Bin indices in ``0..levels - 1``.
    """
    levels = _check_levels(levels)
    v = _as_points(vertices, "vertices")
    if not (np.issubdtype(v.dtype, np.floating) or np.issubdtype(v.dtype, np.integer)):
        raise ValueError(f"vertices must be a real numeric array, not dtype {v.dtype}")
    v = v.astype(np.float64, copy=False)
    if not np.isfinite(v).all():
        raise ValueError("vertices contain NaN or Inf coordinates")
    q = np.floor((v + 0.5) * levels)
    np.clip(q, 0, levels - 1, out=q)
    return q.astype(_coordinate_dtype(levels))


def dequantize(q, levels: int = DEFAULT_LEVELS) -> np.ndarray:
    """Bin centres of discretized coordinates: ``(q + 0.5) / levels - 0.5``.

    Parameters
    ----------
    q : (V, 3) int
        Bin indices in ``0..levels - 1``, as from :func:`discretize`.
    levels : int
        Bins per axis (default 128).

    Returns
    -------
    vertices : (V, 3) float32
        Coordinates in the canonical frame, strictly inside ``(-0.5, 0.5)``; ``discretize`` maps
        them back to ``q``.
    """
    levels = _check_levels(levels)
    q = _as_points(q, "q")
    if not np.issubdtype(q.dtype, np.integer):
        raise ValueError(f"q must be an integer array, not dtype {q.dtype}")
    if q.size and (q.min() < 0 or q.max() >= levels):
        raise ValueError(
            f"q spans {int(q.min())}..{int(q.max())}, outside the bins 0..{levels - 1}"
        )
    return ((q.astype(np.float64) + 0.5) / levels - 0.5).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Canonical ordering
# --------------------------------------------------------------------------------------------


def _check_faces(faces, n_vertices: int | None = None) -> np.ndarray:
    """``faces`` as a validated ``(F, 3)`` integer array (not copied when already one)."""
    faces = _as_points(faces, "faces")
    if faces.size == 0:
        return faces.astype(np.int64, copy=False)
    if not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must be an integer array, not dtype {faces.dtype}")
    lo, hi = int(faces.min()), int(faces.max())
    if lo < 0:
        raise ValueError(f"faces contain a negative vertex index ({lo})")
    if n_vertices is not None and hi >= n_vertices:
        raise ValueError(
            f"face index out of range: faces reference vertex {hi} but there are "
            f"{n_vertices} vertices"
        )
    return faces


def _pack_key(columns: list[np.ndarray], spans: list[int]) -> np.ndarray | None:
    """Mixed-radix key ``((c0 * s1 + c1) * s2 + c2)...`` preserving lexicographic order.

    ``columns`` are non-negative int64 arrays with ``c_i < spans[i]``. Returns None when the
    key would not fit in 62 bits (the caller then falls back to ``np.lexsort``); the key is
    int32 when it fits, which sorts faster.
    """
    total = 1
    for s in spans:
        total *= int(s)
    if total >= _INT64_LIMIT:
        return None
    key = columns[0].copy()
    for c, s in zip(columns[1:], spans[1:]):
        key *= s
        key += c
    if total < _INT32_LIMIT:
        key = key.astype(np.int32)
    return key


def _unique_zyx(qvertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct vertices sorted by (z, y, x), and each input vertex's index among them.

    Returns ``unique : (U, 3)`` (input dtype) and ``inverse : (V,) int64``.
    """
    n = len(qvertices)
    # Column by column: numpy reduces a (V, 3) array along axis 0 far slower than three columns.
    zyx = [qvertices[:, 2], qvertices[:, 1], qvertices[:, 0]]
    lo = [int(c.min()) for c in zyx]
    spans = [int(c.max()) - low + 1 for c, low in zip(zyx, lo)]
    if qvertices.dtype == np.uint64:  # subtract first: the values may not fit int64
        offsets = [(c - np.uint64(low)).astype(np.int64) for c, low in zip(zyx, lo)]
    else:
        offsets = [c.astype(np.int64) - low for c, low in zip(zyx, lo)]
    key = _pack_key(offsets, spans)
    if key is None:
        order = np.lexsort((qvertices[:, 0], qvertices[:, 1], qvertices[:, 2]))
        s = qvertices[order]
        first = np.empty(n, dtype=bool)
        first[0] = True
        np.any(s[1:] != s[:-1], axis=1, out=first[1:])
    else:
        key_range = spans[0] * spans[1] * spans[2]
        if key_range <= _TABLE_RATIO * n:
            # Dense vertices (unwelded soups: each coordinate cell holds several copies): a
            # presence table over all cells ranks them in O(cells), cheaper than the sort.
            present = np.zeros(key_range, dtype=bool)
            present[key] = True
            # (a uint8 view: numpy's cumsum over bool is several times slower)
            rank = np.cumsum(present.view(np.uint8), dtype=np.int32)  # key_range < 2**31
            inverse = rank[key].astype(np.int64)
            inverse -= 1
            representative = np.empty(int(rank[-1]), dtype=np.int64)
            representative[inverse] = np.arange(n)
            return np.take(qvertices, representative, axis=0), inverse
        order = np.argsort(key)
        key = key[order]
        first = np.empty(n, dtype=bool)
        first[0] = True
        np.not_equal(key[1:], key[:-1], out=first[1:])
    inverse = np.empty(n, dtype=np.int64)
    inverse[order] = np.cumsum(first) - 1
    # np.take: several times faster than fancy indexing on narrow (V, 3) rows
    return np.take(qvertices, order[first], axis=0), inverse


def _empty_mesh(dtype) -> tuple[np.ndarray, np.ndarray]:
    return np.empty((0, 3), dtype=dtype), np.empty((0, 3), dtype=np.int32)


def order_mesh(qvertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Canonical form of a mesh whose vertices are already discretized.

    Steps, in the order that defines the result:

    1. merge vertices with identical integer coordinates and remap the faces;
    2. drop faces with a repeated vertex index, then duplicate faces (same vertex set, whatever
       the winding; opposite windings are settled by :data:`WINDING_TIE_RULE`), then vertices no
       face uses;
    3. number the vertices in (z, y, x) lexicographic order, lowest first (z is vertical);
    4. rotate each face cyclically so that its smallest index comes first (the winding is kept);
    5. order the faces by their sorted index triple (lowest index, then middle, then highest).

    The output depends only on the mesh: any permutation of the input vertices or faces, and any
    cyclic rotation of a face's indices, gives identical arrays.

    Parameters
    ----------
    qvertices : (V, 3) int
        Integer coordinates, e.g. from :func:`discretize`.
    faces : (F, 3) int
        Vertex indices into ``qvertices``; their winding defines each face's orientation.

    Returns
    -------
    vertices : (V', 3) int, the input's dtype
        Distinct, referenced vertices sorted by (z, y, x).
    faces : (F', 3) int32
        Each face rotated so ``faces[:, 0]`` is its smallest index, rows ordered by sorted triple.
        ``(0, 3)`` arrays when nothing survives.

    Raises
    ------
    ValueError
        For arrays that are not ``(N, 3)``, non-integer arrays, or face indices out of range.
    """
    qvertices = _as_points(qvertices, "qvertices")
    if not np.issubdtype(qvertices.dtype, np.integer):
        raise ValueError(
            f"qvertices must be an integer array (discretize float coordinates first), "
            f"not dtype {qvertices.dtype}"
        )
    return _order_checked(qvertices, _check_faces(faces, len(qvertices)))


def _order_checked(qvertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`order_mesh` on arrays already validated."""
    if len(faces) == 0:
        return _empty_mesh(qvertices.dtype)

    # 1 + 3. Ranking distinct coordinates in (z, y, x) order merges coincident vertices and gives
    # the final vertex order in one sort; dropping unused vertices later keeps that order.
    unique, inverse = _unique_zyx(qvertices)
    f0, f1, f2 = inverse[faces[:, 0]], inverse[faces[:, 1]], inverse[faces[:, 2]]  # (F,) int64

    # 2a. Degenerate faces (a repeated index, including ones created by merging).
    keep = (f0 != f1) & (f1 != f2) & (f2 != f0)
    if not keep.all():
        f0, f1, f2 = f0[keep], f1[keep], f2[keep]
    if len(f0) == 0:
        return _empty_mesh(qvertices.dtype)

    # 4 + 5. Describe each face by its sorted triple (a, b, c) and one winding bit: 0 when the
    # face is a cyclic rotation of (a, b, c), 1 when it is one of (a, c, b). Three distinct
    # indices in cyclic order are an even permutation of their sorted order exactly when one
    # of the three cyclic "descents" holds, so the XOR of the three comparisons is "ascending".
    a = np.minimum(np.minimum(f0, f1), f2)
    c = np.maximum(np.maximum(f0, f1), f2)
    b = f0 + f1 + f2 - a - c
    flipped = ~((f0 > f1) ^ (f1 > f2) ^ (f2 > f0))
    n = len(unique)

    # Sorting by (a, b, c, winding) orders faces by sorted triple and puts the winding bit 0
    # first among duplicates, so keeping the first of each triple applies WINDING_TIE_RULE.
    key = _pack_key([a, b, c, flipped.astype(np.int64)], [n, n, n, 2])
    if key is not None:
        key.sort()
        triple = key >> 1
        first = np.empty(len(key), dtype=bool)
        first[0] = True
        np.not_equal(triple[1:], triple[:-1], out=first[1:])
        key = key[first].astype(np.int64, copy=False)
        flipped = (key & 1).astype(bool)
        key >>= 1
        c = key % n
        key //= n
        b = key % n
        a = key // n
    else:
        order = np.lexsort((flipped, c, b, a))
        a, b, c, flipped = a[order], b[order], c[order], flipped[order]
        first = np.empty(len(a), dtype=bool)
        first[0] = True
        first[1:] = (a[1:] != a[:-1]) | (b[1:] != b[:-1]) | (c[1:] != c[:-1])
        a, b, c, flipped = a[first], b[first], c[first], flipped[first]
    out = np.empty((len(a), 3), dtype=np.int64)
    out[:, 0] = a
    out[:, 1] = np.where(flipped, c, b)
    out[:, 2] = np.where(flipped, b, c)

    # 2c. Unused vertices. The remap is monotonic, so vertex order, face rotation and face
    # order all survive it.
    used = np.zeros(n, dtype=bool)
    used[out.ravel()] = True
    if used.all():
        return unique, out.astype(np.int32)
    remap = np.cumsum(used, dtype=np.int64) - 1
    return np.take(unique, np.flatnonzero(used), axis=0), remap[out].astype(np.int32)


#: Faces that discretization spoils without merging their vertices (see
#: :func:`quantization_defects`); :func:`quantize_mesh` can drop them.
FACE_DEFECTS: tuple[str, ...] = ("zero_area", "flipped")


def quantization_defects(vertices, faces, levels: int = DEFAULT_LEVELS) -> dict[str, np.ndarray]:
    """Which faces keep three distinct vertices when discretized, and which of those it spoils.

    Parameters
    ----------
    vertices : (V, 3) float, canonical frame.
    faces : (F, 3) int

    Returns ``{"distinct", "zero_area", "flipped"}``, each ``(F,) bool``: ``distinct``, the
    face's three discretized vertices differ (the others collapse and :func:`order_mesh` drops
    them); ``zero_area``, distinct but collinear on the integer grid (exactly: integer cross
    product zero); ``flipped``, distinct, not zero-area, and its discretized normal points
    against the float face's (negative dot product): the face now shows its back.
    """
    vertices = _as_points(vertices, "vertices")
    faces = _check_faces(faces, len(vertices))
    q = discretize(vertices, levels).astype(np.int64)
    a, b, c = q[faces[:, 0]], q[faces[:, 1]], q[faces[:, 2]]
    distinct = ~((a == b).all(axis=1) | (b == c).all(axis=1) | (c == a).all(axis=1))
    normal_q = np.cross(b - a, c - a)  # exact in int64: coordinates < 2^16
    v = vertices.astype(np.float64)
    normal_f = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    zero_area = distinct & ~normal_q.any(axis=1)
    flipped = distinct & ~zero_area & (np.einsum("ij,ij->i", normal_q.astype(np.float64), normal_f) < 0)
    return {"distinct": distinct, "zero_area": zero_area, "flipped": flipped}


def quantize_mesh(
    vertices, faces, levels: int = DEFAULT_LEVELS, drop: tuple[str, ...] = (), defects: dict | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Discretize a canonical-frame mesh and put it in canonical order.

    ``order_mesh(discretize(vertices, levels), faces)``; see those two functions. ``drop`` names
    :data:`FACE_DEFECTS` to remove first (see :func:`quantization_defects`; ``defects``: its
    result for these arguments, if the caller has it already); by default every face with three
    distinct discretized vertices is kept.

    Parameters
    ----------
    vertices : (V, 3) float
        Coordinates in the canonical frame (centred, longest side 1).
    faces : (F, 3) int
        Vertex indices.
    levels : int
        Bins per axis (default 128).
    drop : tuple of str
        Defects whose faces are left out, from :data:`FACE_DEFECTS`.

    Returns
    -------
    vertices : (V', 3) uint8 (uint16 if ``levels > 256``)
    faces : (F', 3) int32
    """
    vertices = _as_points(vertices, "vertices")
    faces = _check_faces(faces, len(vertices))
    if drop:
        unknown = set(drop) - set(FACE_DEFECTS)
        if unknown:
            raise ValueError(f"drop: unknown defects {sorted(unknown)}; known: {', '.join(FACE_DEFECTS)}")
        if defects is None:
            defects = quantization_defects(vertices, faces, levels)
        bad = np.zeros(len(faces), dtype=bool)
        for name in drop:
            bad |= defects[name]
        faces = faces[~bad]
    return _order_checked(discretize(vertices, levels), faces)


# --------------------------------------------------------------------------------------------
# Face adjacency
# --------------------------------------------------------------------------------------------


def face_adjacency(faces) -> np.ndarray:
    """Pairs of faces that share an edge, found by sorting edges (no face-by-face comparison).

    An edge is an unordered vertex pair, so faces of either winding are adjacent. An edge shared
    by ``k > 2`` faces (non-manifold) yields all ``k * (k - 1) / 2`` pairs. Edges whose two ends
    are the same vertex are ignored, and a face is never paired with itself.

    Parameters
    ----------
    faces : (F, 3) int
        Vertex indices (any non-negative integers).

    Returns
    -------
    pairs : (E, 2) int32
        Face indices ``(i, j)`` with ``i < j``, unique, sorted lexicographically.
    """
    faces = _check_faces(faces)
    n_faces = len(faces)
    if n_faces >= _INT32_LIMIT:
        raise ValueError(f"{n_faces} faces do not fit the int32 face indices of the result")
    if n_faces < 2:
        return np.empty((0, 2), dtype=np.int32)
    f = faces.astype(np.int64, copy=False)
    g = f[:, [1, 2, 0]]
    lo = np.minimum(f, g).ravel()  # (3F,) edge (f0, f1), (f1, f2), (f2, f0) of every face
    hi = np.maximum(f, g).ravel()
    face = np.arange(3 * n_faces, dtype=np.int64) // 3
    proper = lo != hi
    if not proper.all():
        lo, hi, face = lo[proper], hi[proper], face[proper]
    if len(lo) < 2:
        return np.empty((0, 2), dtype=np.int32)
    n = int(hi.max()) + 1

    # Sort edge occurrences by (edge, face): equal edges become runs, faces ascending in each.
    key = _pack_key([lo, hi, face], [n, n, n_faces])
    if key is not None:
        key.sort()
        key = key.astype(np.int64, copy=False)
        edge = key // n_faces
        face = key - edge * n_faces
    else:
        order = np.lexsort((face, hi, lo))
        lo, hi, face = lo[order], hi[order], face[order]
        edge = None
    m = len(face)
    if edge is not None:
        same = edge[1:] == edge[:-1]
    else:
        same = (lo[1:] == lo[:-1]) & (hi[1:] == hi[:-1])

    if not (same[1:] & same[:-1]).any():
        # Every edge is shared by at most two faces: pairs are neighbours in the sorted list.
        first = np.flatnonzero(same)
        src, dst = face[first], face[first + 1]
    else:
        # Runs of k occurrences: pair each occurrence with every later one in its run.
        start = np.empty(m, dtype=bool)
        start[0] = True
        np.logical_not(same, out=start[1:])
        run_end = np.append(np.flatnonzero(start)[1:], m)
        later = run_end[np.cumsum(start) - 1] - np.arange(m) - 1  # (m,) later ones in run
        src_pos = np.repeat(np.arange(m), later)
        skip = np.repeat(np.cumsum(later) - later, later)
        dst_pos = src_pos + 1 + (np.arange(len(src_pos)) - skip)
        src, dst = face[src_pos], face[dst_pos]
    distinct = src != dst  # a degenerate face can list the same edge twice
    src, dst = src[distinct], dst[distinct]
    if len(src) == 0:
        return np.empty((0, 2), dtype=np.int32)

    # Faces ascend inside a run, so src < dst already; sort and de-duplicate (two faces over
    # the same vertex set share three edges).
    pair = src * n_faces + dst  # < 2**62 as n_faces < 2**31
    if n_faces * n_faces < _INT32_LIMIT:
        pair = pair.astype(np.int32)
    pair = np.unique(pair).astype(np.int64, copy=False)
    out = np.empty((len(pair), 2), dtype=np.int32)
    out[:, 0] = pair // n_faces
    out[:, 1] = pair - out[:, 0].astype(np.int64) * n_faces
    return out


def adjacency_csr(pairs, n_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric compressed-sparse-row form of a face adjacency.

    Parameters
    ----------
    pairs : (E, 2) int
        Face pairs, as from :func:`face_adjacency` (unique, ``i != j``); each contributes both
        directions.
    n_faces : int
        Number of faces (rows), at least one more than the largest index in ``pairs``.

    Returns
    -------
    offsets : (n_faces + 1,) int64
        Face ``i``'s neighbours are ``neighbours[offsets[i]:offsets[i + 1]]``.
    neighbours : (2E,) int32
        Neighbour face indices, ascending within each face.
    """
    if isinstance(n_faces, (bool, np.bool_)) or not isinstance(n_faces, (int, np.integer)):
        raise ValueError(f"n_faces must be an integer, not {n_faces!r}")
    n_faces = int(n_faces)
    if n_faces < 0:
        raise ValueError(f"n_faces must be non-negative, not {n_faces}")
    pairs = np.asarray(pairs)
    if pairs.size == 0 and pairs.ndim < 2:
        pairs = pairs.reshape(0, 2)
    if pairs.ndim != 2 or pairs.shape[1] != 2:
        raise ValueError(f"pairs must have shape (E, 2), got {pairs.shape}")
    if pairs.size and not np.issubdtype(pairs.dtype, np.integer):
        raise ValueError(f"pairs must be an integer array, not dtype {pairs.dtype}")
    if pairs.size and (pairs.min() < 0 or pairs.max() >= n_faces):
        raise ValueError(
            f"pairs reference faces {int(pairs.min())}..{int(pairs.max())} but n_faces is {n_faces}"
        )
    p = pairs.astype(np.int64, copy=False)
    src = np.concatenate([p[:, 0], p[:, 1]])
    dst = np.concatenate([p[:, 1], p[:, 0]])
    key = np.sort(src * max(n_faces, 1) + dst)
    src = key // max(n_faces, 1)
    neighbours = (key - src * n_faces).astype(np.int32)
    offsets = np.zeros(n_faces + 1, dtype=np.int64)
    np.cumsum(np.bincount(src, minlength=n_faces), out=offsets[1:])
    return offsets, neighbours
