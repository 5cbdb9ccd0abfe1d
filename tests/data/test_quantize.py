"""Discretization, canonical ordering and face adjacency (meshgpt_data.mesh.quantize).

Hand-made meshes with exact expected arrays, then Hypothesis properties checked against
independent brute-force references (Python sets over coordinate tuples, all-pairs adjacency).
"""

from itertools import combinations, pairwise
from pathlib import Path

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from meshgpt_data.mesh.quantize import (
    DEFAULT_LEVELS,
    adjacency_csr,
    dequantize,
    discretize,
    face_adjacency,
    order_mesh,
    quantize_mesh,
)

# --------------------------------------------------------------------------------------------
# helpers: independent references
# --------------------------------------------------------------------------------------------


def normals(v, f):
    t = np.asarray(v, dtype=np.float64)[f]
    return np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])


def to_unit_box(v):
    """Centre the bounding box at the origin and scale its longest side to 1."""
    lo, hi = v.min(axis=0), v.max(axis=0)
    return (v - (lo + hi) / 2) / (hi - lo).max()


def canonical_rotation(tri):
    """A cyclic rotation of a tuple of three items starting at its smallest item."""
    k = min(range(3), key=lambda i: tri[i])
    return tri[k:] + tri[:k]


def oriented_triangles(qv, f):
    """{vertex set: set of oriented coordinate triples} over faces with 3 distinct corners."""
    out: dict[frozenset, set] = {}
    for face in np.asarray(f).tolist():
        tri = tuple(tuple(qv[i].tolist()) for i in face)
        if len(set(tri)) == 3:
            out.setdefault(frozenset(tri), set()).add(canonical_rotation(tri))
    return out


def assert_canonical(v, f, dtype=None):
    """Every invariant of order_mesh's output."""
    assert v.ndim == 2 and v.shape[1] == 3
    assert f.ndim == 2 and f.shape[1] == 3 and f.dtype == np.int32
    if dtype is not None:
        assert v.dtype == dtype
    rows = [tuple(r) for r in v[:, [2, 1, 0]].tolist()]
    assert all(p < q for p, q in pairwise(rows)), "vertices unique and sorted by z, y, x"
    if len(f) == 0:
        assert len(v) == 0
        return
    assert f.min() >= 0 and f.max() < len(v)
    assert set(f.ravel().tolist()) == set(range(len(v))), "every vertex referenced"
    assert ((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])).all()
    assert ((f[:, 0] < f[:, 1]) & (f[:, 0] < f[:, 2])).all(), "smallest index first"
    triples = [tuple(t) for t in np.sort(f, axis=1).tolist()]
    assert all(p < q for p, q in pairwise(triples)), "sorted triples, strictly (unique)"


def brute_force_adjacency(faces):
    edge_sets = [
        {frozenset(e) for e in ((a, b), (b, c), (c, a)) if e[0] != e[1]}
        for a, b, c in np.asarray(faces).tolist()
    ]
    return sorted(
        (i, j) for i, j in combinations(range(len(edge_sets)), 2) if edge_sets[i] & edge_sets[j]
    )


# --------------------------------------------------------------------------------------------
# strategies
# --------------------------------------------------------------------------------------------


DUPLICATE_ORDERS = [(0, 1, 2), (1, 2, 0), (2, 0, 1), (0, 2, 1), (2, 1, 0), (1, 0, 2)]


@st.composite
def drawn_meshes(draw, max_coord, max_vertices, max_faces):
    """Meshes drawn element by element: Hypothesis shrinks these to minimal failing cases."""
    n_v = draw(st.integers(3, max_vertices))
    coord = st.integers(0, draw(st.integers(1, max_coord)))
    qv = np.array(draw(st.lists(st.tuples(coord, coord, coord), min_size=n_v, max_size=n_v)))
    idx = st.integers(0, n_v - 1)
    faces = draw(st.lists(st.tuples(idx, idx, idx), min_size=1, max_size=max_faces))
    copies = draw(
        st.lists(st.tuples(st.integers(0, len(faces) - 1), st.integers(0, 5)), max_size=6)
    )
    for k, how in copies:  # duplicates: rotated (same winding) or reversed
        faces.append(tuple(faces[k][i] for i in DUPLICATE_ORDERS[how]))
    return qv.astype(np.uint8), np.array(faces, dtype=np.int64).reshape(-1, 3)


@st.composite
def seeded_meshes(draw, max_coord, max_vertices, max_faces):
    """Meshes from a seeded generator: bulkier, more faces survive cleaning."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    n_v = int(rng.integers(3, max_vertices + 1))
    qv = rng.integers(0, int(rng.integers(1, max_coord + 1)) + 1, (n_v, 3))
    faces = rng.integers(0, n_v, (int(rng.integers(1, max_faces + 1)), 3))
    copies = faces[rng.integers(0, len(faces), int(rng.integers(0, 7)))]
    copies = copies[
        np.arange(len(copies))[:, None], np.array(DUPLICATE_ORDERS)[rng.integers(0, 6, len(copies))]
    ]
    return qv.astype(np.uint8), np.concatenate([faces, copies]).astype(np.int64)


def integer_meshes(max_coord=4, max_vertices=14, max_faces=24):
    """Small integer meshes with coincident vertices, repeated indices and duplicate faces.

    Coordinates come from a small grid (so vertices coincide), and some faces are appended again
    rotated or reversed (duplicates of either winding).
    """
    return st.one_of(
        drawn_meshes(max_coord, max_vertices, max_faces),
        seeded_meshes(max_coord, max_vertices, max_faces),
    )


def shuffle_mesh(qv, f, seed):
    """The same mesh with vertices and faces permuted and each face rotated cyclically."""
    rng = np.random.default_rng(seed)
    vperm = rng.permutation(len(qv))
    inv = np.empty_like(vperm)
    inv[vperm] = np.arange(len(vperm))
    qv2 = qv[vperm]
    f2 = inv[f][rng.permutation(len(f))]
    shift = rng.integers(0, 3, len(f2))
    f2 = f2[np.arange(len(f2))[:, None], (np.arange(3)[None, :] + shift[:, None]) % 3]
    return qv2, f2


# --------------------------------------------------------------------------------------------
# discretize / dequantize
# --------------------------------------------------------------------------------------------


def test_discretize_formula_and_clipping():
    v = np.array(
        [
            [-0.5, 0.5, 0.0],  # the box's faces: 0.5 exactly falls in the top bin, clipped
            [-0.6, 0.7, 1 / 128 - 0.5],  # outside the box: clipped; a bin edge belongs upward
            [np.nextafter(1 / 128 - 0.5, -1), 0.49999, -1e-12],
        ]
    )
    q = discretize(v)
    assert q.dtype == np.uint8
    assert q.tolist() == [[0, 127, 64], [0, 127, 1], [0, 127, 63]]
    assert DEFAULT_LEVELS == 128
    np.testing.assert_array_equal(discretize(v), discretize(v, 128))


def test_discretize_matches_formula_on_random_points():
    rng = np.random.default_rng(0)
    v = rng.uniform(-0.7, 0.7, (1000, 3))
    for levels in (2, 128, 256, 1000):
        expect = np.clip(np.floor((v + 0.5) * levels), 0, levels - 1)
        np.testing.assert_array_equal(discretize(v, levels), expect)


def test_discretize_dtype_by_levels():
    v = np.array([[0.5, -0.5, 0.0]])
    assert discretize(v, 256).dtype == np.uint8
    assert discretize(v, 256).tolist() == [[255, 0, 128]]
    assert discretize(v, 257).dtype == np.uint16
    assert discretize(v, 65536).tolist() == [[65535, 0, 32768]]


def test_discretize_float32_and_float64_agree():
    rng = np.random.default_rng(1)
    v = rng.uniform(-0.5, 0.5, (1000, 3)).astype(np.float32)
    np.testing.assert_array_equal(discretize(v), discretize(v.astype(np.float64)))


def test_dequantize_formula():
    q = np.array([[0, 127, 64]], dtype=np.uint8)
    d = dequantize(q)
    assert d.dtype == np.float32 and d.shape == (1, 3)
    np.testing.assert_array_equal(d, [[0.5 / 128 - 0.5, 127.5 / 128 - 0.5, 64.5 / 128 - 0.5]])


@pytest.mark.parametrize("levels", [1, 2, 128, 256, 1000, 65536])
def test_discretize_inverts_dequantize_for_every_bin(levels):
    q = np.repeat(np.arange(levels)[:, None], 3, axis=1)
    np.testing.assert_array_equal(discretize(dequantize(q, levels), levels), q)


def test_discretize_and_dequantize_reject_bad_input():
    with pytest.raises(ValueError, match="NaN or Inf"):
        discretize(np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(ValueError, match="shape"):
        discretize(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="levels"):
        discretize(np.zeros((1, 3)), 0)
    with pytest.raises(ValueError, match="levels"):
        discretize(np.zeros((1, 3)), 65537)
    with pytest.raises(ValueError, match="levels"):
        discretize(np.zeros((1, 3)), 12.0)
    with pytest.raises(ValueError, match="outside the bins"):
        dequantize(np.array([[0, 0, 128]]))
    with pytest.raises(ValueError, match="integer"):
        dequantize(np.zeros((1, 3)))
    assert discretize(np.zeros((0, 3))).shape == (0, 3)
    assert dequantize(np.zeros((0, 3), dtype=np.uint8)).shape == (0, 3)


# --------------------------------------------------------------------------------------------
# order_mesh / quantize_mesh: hand-made meshes
# --------------------------------------------------------------------------------------------


def test_order_mesh_hand_made():
    qv = np.array(
        [
            [0, 0, 1],  # -> 3 (highest z)
            [0, 0, 0],  # -> 0
            [1, 0, 0],  # -> 1
            [0, 1, 0],  # -> 2
            [0, 0, 0],  # coincides with vertex 1
            [9, 9, 9],  # unreferenced
        ],
        dtype=np.uint8,
    )
    f = np.array(
        [
            [0, 1, 2],  # (3, 0, 1) -> rotated (0, 1, 3)
            [2, 3, 4],  # (1, 2, 0) -> (0, 1, 2)
            [4, 2, 3],  # (0, 1, 2): duplicate of the previous face
            [0, 0, 1],  # repeated index
            [1, 3, 0],  # (0, 2, 3)
            [1, 2, 4],  # (0, 1, 0): repeated index after merging
        ]
    )
    v, faces = order_mesh(qv, f)
    assert v.dtype == np.uint8
    assert v.tolist() == [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    assert faces.dtype == np.int32
    assert faces.tolist() == [[0, 1, 2], [0, 1, 3], [0, 2, 3]]


def test_order_mesh_sorts_by_z_then_y_then_x():
    qv = np.array([[2, 0, 0], [0, 0, 1], [0, 1, 0], [1, 0, 0], [0, 2, 0]], dtype=np.int16)
    f = np.array([[0, 1, 2], [3, 4, 1]])
    v, faces = order_mesh(qv, f)
    assert v.dtype == np.int16
    assert v.tolist() == [[1, 0, 0], [2, 0, 0], [0, 1, 0], [0, 2, 0], [0, 0, 1]]
    # (0,1,2) -> (1, 4, 2) -> rotated (1, 4, 2); (3,4,1) -> (0, 3, 4)
    assert faces.tolist() == [[0, 3, 4], [1, 4, 2]]


def test_order_mesh_rotates_and_never_sorts():
    qv = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.uint8)
    assert order_mesh(qv, [[2, 0, 1]])[1].tolist() == [[0, 1, 2]]
    assert order_mesh(qv, [[2, 1, 0]])[1].tolist() == [[0, 2, 1]]
    assert order_mesh(qv, [[1, 0, 2]])[1].tolist() == [[0, 2, 1]]


@pytest.mark.parametrize(
    "faces",
    [
        [[0, 1, 2], [0, 2, 1]],
        [[0, 2, 1], [0, 1, 2]],
        [[2, 1, 0], [1, 2, 0], [2, 0, 1]],
        [[1, 0, 2], [1, 2, 0]],
    ],
)
def test_opposite_windings_keep_ascending_one(faces):
    """The tie rule: of (a, b, c) and (a, c, b), a < b < c, keep (a, b, c), whatever comes first."""
    qv = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.uint8)
    assert order_mesh(qv, faces)[1].tolist() == [[0, 1, 2]]


@pytest.mark.parametrize(
    "faces, expect",
    [
        ([[0, 2, 1], [3, 4, 5]], [[0, 1, 2]]),  # both windings: the ascending one
        ([[3, 5, 4], [0, 1, 2]], [[0, 1, 2]]),
        ([[5, 4, 3], [2, 1, 0]], [[0, 2, 1]]),  # one winding twice: that winding
    ],
)
def test_opposite_windings_after_merging(faces, expect):
    # two copies of one triangle over distinct (unwelded) vertex indices
    qv = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]] * 2, dtype=np.uint8)
    assert order_mesh(qv, faces)[1].tolist() == expect


def test_order_mesh_empty_and_all_dropped():
    for dtype in (np.uint8, np.uint16, np.int64):
        v, f = order_mesh(np.zeros((0, 3), dtype=dtype), np.zeros((0, 3), dtype=np.int64))
        assert v.shape == (0, 3) and v.dtype == dtype and f.shape == (0, 3) and f.dtype == np.int32
    qv = np.array([[0, 0, 0], [0, 0, 0], [1, 1, 1]], dtype=np.uint8)
    v, f = order_mesh(qv, [[0, 1, 2], [2, 2, 0]])
    assert v.shape == (0, 3) and v.dtype == np.uint8 and f.shape == (0, 3)
    v, f = order_mesh(qv, [])
    assert v.shape == (0, 3) and f.shape == (0, 3)


def test_order_mesh_wide_and_negative_coordinates():
    # coordinates whose packed key would not fit 62 bits: the lexsort path
    big = 2**40
    qv = np.array([[big, -big, 0], [0, 0, big], [-big, big, 0], [0, 0, -big]], dtype=np.int64)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    v, faces = order_mesh(qv, f)
    assert v.tolist() == [[0, 0, -big], [big, -big, 0], [-big, big, 0], [0, 0, big]]
    assert faces.tolist() == [[0, 1, 2], [1, 3, 2]]
    assert_canonical(v, faces, np.int64)


def test_order_mesh_rejects_bad_input():
    qv = np.zeros((3, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match="shape"):
        order_mesh(np.zeros((3, 2), dtype=np.uint8), [[0, 1, 2]])
    with pytest.raises(ValueError, match="shape"):
        order_mesh(qv, [[0, 1, 2, 0]])
    with pytest.raises(ValueError, match="integer"):
        order_mesh(qv.astype(float), [[0, 1, 2]])
    with pytest.raises(ValueError, match="integer"):
        order_mesh(qv, np.array([[0.0, 1.0, 2.0]]))
    with pytest.raises(ValueError, match="out of range"):
        order_mesh(qv, [[0, 1, 3]])
    with pytest.raises(ValueError, match="negative"):
        order_mesh(qv, [[0, -1, 2]])
    with pytest.raises(ValueError, match="out of range"):
        quantize_mesh(np.zeros((3, 3)), [[0, 1, 3]])


def test_quantize_mesh_tetrahedron():
    v = np.array([[0.5, -0.5, -0.5], [-0.5, 0.5, -0.5], [-0.5, -0.5, -0.5], [0.0, 0.0, 0.5]])
    f = np.array([[0, 1, 2], [0, 3, 1], [1, 3, 2], [2, 3, 0]])
    qv, qf = quantize_mesh(v, f)
    assert qv.dtype == np.uint8 and qf.dtype == np.int32
    assert qv.tolist() == [[0, 0, 0], [127, 0, 0], [0, 127, 0], [64, 64, 127]]
    # input vertex i -> output index: 0->1, 1->2, 2->0, 3->3
    assert qf.tolist() == [[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]]
    assert quantize_mesh(v, f, levels=300)[0].dtype == np.uint16


def test_sorting_indices_would_flip_faces():
    """Regression guard: rotation keeps orientation where sorting the triple flips it."""
    mesh = trimesh.creation.icosphere(subdivisions=2)
    v = to_unit_box(mesh.vertices)
    qv, qf = quantize_mesh(v, mesh.faces)
    assert len(qf) == len(mesh.faces)  # nothing collapses at this size
    # match each output face to its input face through the (bijective here) vertex map
    vmap = {tuple(c): i for i, c in enumerate(qv.tolist())}
    to_out = np.array([vmap[tuple(c)] for c in discretize(v).tolist()])
    key = {frozenset(t): k for k, t in enumerate(to_out[mesh.faces].tolist())}
    source = np.array([key[frozenset(t)] for t in qf.tolist()])
    n_in = normals(mesh.vertices, mesh.faces)[source]
    assert (np.einsum("ij,ij->i", normals(dequantize(qv), qf), n_in) > 0).all()
    sorted_faces = np.sort(qf, axis=1)
    flipped = np.einsum("ij,ij->i", normals(dequantize(qv), sorted_faces), n_in) < 0
    assert 0.2 < flipped.mean() < 0.8  # sorting flips about half the faces


# --------------------------------------------------------------------------------------------
# order_mesh / quantize_mesh: properties
# --------------------------------------------------------------------------------------------


@settings(deadline=None, max_examples=1000)
@given(integer_meshes())
def test_order_mesh_output_invariants(mesh):
    qv, f = mesh
    v, faces = order_mesh(qv, f)
    assert_canonical(v, faces, np.uint8)


@settings(deadline=None, max_examples=1000)
@given(integer_meshes(), st.integers(0, 2**32 - 1))
def test_order_mesh_ignores_input_order(mesh, seed):
    qv, f = mesh
    v, faces = order_mesh(qv, f)
    v2, faces2 = order_mesh(*shuffle_mesh(qv, f, seed))
    np.testing.assert_array_equal(v, v2)
    np.testing.assert_array_equal(faces, faces2)
    assert v.dtype == v2.dtype and faces.dtype == faces2.dtype


@settings(deadline=None, max_examples=1000)
@given(integer_meshes())
def test_order_mesh_keeps_geometry_and_winding(mesh):
    """Compared over oriented coordinate triples, independently of any index bookkeeping."""
    qv, f = mesh
    v, faces = order_mesh(qv, f)
    expect = oriented_triangles(qv, f)
    got = oriented_triangles(v, faces)
    assert len(got) == len(faces)  # no output face degenerate or duplicated
    assert got.keys() == expect.keys()  # same vertex sets survive
    for vertex_set, (tri,) in got.items():
        assert tri in expect[vertex_set], "winding of some input face"
    # two windings in the input: the tie rule keeps the face whose rotated triple ascends
    for face in faces.tolist():
        vertex_set = frozenset(tuple(v[i].tolist()) for i in face)
        if len(expect[vertex_set]) == 2:
            assert face[1] < face[2]
    # vertices: exactly the corners of surviving faces
    corners = {c for vertex_set in expect for c in vertex_set}
    assert {tuple(c) for c in v.tolist()} == corners


@settings(deadline=None, max_examples=200)
@given(integer_meshes(max_coord=127))
def test_quantize_mesh_is_idempotent(mesh):
    v, faces = order_mesh(*mesh)
    v2, faces2 = quantize_mesh(dequantize(v), faces)
    np.testing.assert_array_equal(v2, v)
    np.testing.assert_array_equal(faces2, faces)
    v3, faces3 = order_mesh(v, faces)
    np.testing.assert_array_equal(v3, v)
    np.testing.assert_array_equal(faces3, faces)


@settings(deadline=None, max_examples=100)
@given(st.integers(0, 2**32 - 1), st.integers(1, 200), st.sampled_from([8, 128, 1024]))
def test_quantize_mesh_on_float_soups(seed, n_faces, levels):
    rng = np.random.default_rng(seed)
    v = rng.uniform(-0.5, 0.5, (n_faces, 3))
    f = rng.integers(0, n_faces, (n_faces, 3))
    qv, qf = quantize_mesh(v, f, levels)
    assert_canonical(qv, qf, np.uint8 if levels <= 256 else np.uint16)
    np.testing.assert_array_equal(qv, order_mesh(discretize(v, levels), f)[0])
    # permutation invariance holds through discretization too
    perm = rng.permutation(n_faces)  # new vertex k is old vertex perm[k]
    inv = np.argsort(perm)  # old vertex i is new vertex inv[i]
    qv2, qf2 = quantize_mesh(v[perm], inv[f][::-1], levels)
    np.testing.assert_array_equal(qv, qv2)
    np.testing.assert_array_equal(qf, qf2)
    qv3, qf3 = quantize_mesh(dequantize(qv, levels), qf, levels)
    np.testing.assert_array_equal(qv3, qv)
    np.testing.assert_array_equal(qf3, qf)


def real_meshes():
    """trimesh primitives plus real meshes shipped in pymeshlab's wheel (when installed)."""
    meshes = {
        "icosphere": trimesh.creation.icosphere(subdivisions=4),
        "cylinder": trimesh.creation.cylinder(radius=0.3, height=1.0, sections=64),
        "box": trimesh.creation.box(),
    }
    try:
        import pymeshlab

        root = Path(pymeshlab.__file__).parent / "tests" / "sample_meshes"
        for name in ("cow.obj", "bone.ply"):
            if (root / name).exists():
                meshes[name] = trimesh.load(root / name, force="mesh", process=False)
    except ImportError:
        pass
    return meshes


@pytest.mark.parametrize("name", list(real_meshes()))
def test_real_meshes(name):
    mesh = real_meshes()[name]
    v = to_unit_box(np.asarray(mesh.vertices))
    f = np.asarray(mesh.faces)
    qv, qf = quantize_mesh(v, f)
    assert_canonical(qv, qf, np.uint8)
    q_in = discretize(v)
    got, expect = oriented_triangles(qv, qf), oriented_triangles(q_in, f)
    assert got.keys() == expect.keys()
    assert all(t in expect[k] for k, (t,) in got.items())
    np.testing.assert_array_equal(quantize_mesh(dequantize(qv), qf)[1], qf)
    pairs = face_adjacency(qf)
    offsets, neighbours = adjacency_csr(pairs, len(qf))
    assert offsets[-1] == len(neighbours) == 2 * len(pairs)


# --------------------------------------------------------------------------------------------
# face adjacency
# --------------------------------------------------------------------------------------------


def test_adjacency_two_triangles():
    pairs = face_adjacency([[0, 1, 2], [2, 1, 3]])
    assert pairs.dtype == np.int32 and pairs.tolist() == [[0, 1]]


def test_adjacency_fan():
    # four triangles around vertex 0, open fan: 0-1, 1-2, 2-3 share edges
    f = [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]]
    assert face_adjacency(f).tolist() == [[0, 1], [1, 2], [2, 3]]
    # closing the fan adds 0-3
    f.append([0, 5, 1])
    assert face_adjacency(f).tolist() == [[0, 1], [0, 4], [1, 2], [2, 3], [3, 4]]


def test_adjacency_non_manifold_edge():
    # three faces on the edge (0, 1), plus one face touching face 2 only at a vertex
    f = [[0, 1, 2], [1, 0, 3], [0, 1, 4], [4, 5, 6]]
    assert face_adjacency(f).tolist() == [[0, 1], [0, 2], [1, 2]]


def test_adjacency_isolated_and_degenerate():
    assert face_adjacency([[0, 1, 2]]).shape == (0, 2)
    assert face_adjacency([[0, 1, 2], [3, 4, 5]]).shape == (0, 2)
    assert face_adjacency(np.zeros((0, 3), dtype=np.int64)).shape == (0, 2)
    # a degenerate face lists edge (0, 1) twice but never pairs with itself
    assert face_adjacency([[0, 1, 0], [5, 6, 7]]).shape == (0, 2)
    assert face_adjacency([[0, 1, 0], [1, 0, 2]]).tolist() == [[0, 1]]
    # duplicate faces share three edges, one pair
    assert face_adjacency([[0, 1, 2], [2, 1, 0]]).tolist() == [[0, 1]]


def test_adjacency_matches_trimesh_on_a_closed_mesh():
    mesh = trimesh.creation.icosphere(subdivisions=3)
    expect = np.sort(trimesh.graph.face_adjacency(mesh.faces), axis=1)
    expect = expect[np.lexsort((expect[:, 1], expect[:, 0]))]
    np.testing.assert_array_equal(face_adjacency(mesh.faces), expect)


@settings(deadline=None, max_examples=1000)
@given(integer_meshes(max_vertices=8, max_faces=20))
def test_adjacency_matches_brute_force(mesh):
    _, f = mesh
    pairs = face_adjacency(f)
    assert pairs.dtype == np.int32 and pairs.shape[1] == 2
    assert [tuple(p) for p in pairs.tolist()] == brute_force_adjacency(f)


@settings(deadline=None, max_examples=200)
@given(integer_meshes(max_vertices=8, max_faces=20))
def test_adjacency_csr_is_symmetric_and_sorted(mesh):
    _, f = mesh
    pairs = face_adjacency(f)
    offsets, neighbours = adjacency_csr(pairs, len(f))
    assert offsets.dtype == np.int64 and offsets.shape == (len(f) + 1,)
    assert neighbours.dtype == np.int32 and neighbours.shape == (2 * len(pairs),)
    assert offsets[0] == 0 and (np.diff(offsets) >= 0).all()
    edges = set()
    for i in range(len(f)):
        row = neighbours[offsets[i] : offsets[i + 1]].tolist()
        assert row == sorted(set(row))
        edges |= {(i, j) for j in row}
    assert edges == {(i, j) for i, j in pairs.tolist()} | {(j, i) for i, j in pairs.tolist()}


def test_adjacency_csr_hand_made_and_validation():
    offsets, neighbours = adjacency_csr(np.array([[0, 2], [1, 2]]), 4)
    assert offsets.tolist() == [0, 1, 2, 4, 4]
    assert neighbours.tolist() == [2, 2, 0, 1]
    offsets, neighbours = adjacency_csr(np.zeros((0, 2), dtype=np.int32), 3)
    assert offsets.tolist() == [0, 0, 0, 0] and neighbours.shape == (0,)
    with pytest.raises(ValueError, match="n_faces"):
        adjacency_csr([[0, 3]], 3)
    with pytest.raises(ValueError, match="shape"):
        adjacency_csr([[0, 1, 2]], 3)
    with pytest.raises(ValueError, match="negative"):
        face_adjacency([[0, -1, 2]])


@settings(deadline=None, max_examples=100)
@given(integer_meshes(max_coord=127))
def test_lexsort_fallback_agrees_with_packed_keys(mesh):
    """Keys too wide for 62 bits (huge meshes, wide coordinates) take np.lexsort instead."""
    from meshgpt_data.mesh import quantize

    qv, f = mesh
    packed = order_mesh(qv, f), face_adjacency(f)
    original = quantize._pack_key
    quantize._pack_key = lambda columns, spans: None
    try:
        fallback = order_mesh(qv, f), face_adjacency(f)
    finally:
        quantize._pack_key = original
    for x, y in zip(packed[0], fallback[0]):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(packed[1], fallback[1])


@settings(deadline=None, max_examples=100)
@given(integer_meshes())
def test_presence_table_agrees_with_sort(mesh):
    """Dense vertex sets are ranked with a presence table: same result as the sort."""
    from meshgpt_data.mesh import quantize

    qv, f = mesh
    original = quantize._TABLE_RATIO
    results = []
    try:
        for ratio in (0, 10**9):  # never / always the table
            quantize._TABLE_RATIO = ratio
            results.append(order_mesh(qv, f))
    finally:
        quantize._TABLE_RATIO = original
    for x, y in zip(*results):
        np.testing.assert_array_equal(x, y)
        assert x.dtype == y.dtype
