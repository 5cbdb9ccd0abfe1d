import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from meshgpt_data.mesh.geometry import (
    UP_AXIS_PERMUTATIONS,
    GeometryError,
    clean_mesh,
    face_areas,
    remove_duplicate_faces,
    remove_unreferenced_vertices,
    to_canonical_frame,
    validate,
    weld_vertices,
)


def normals(v, f):
    t = v[f]
    return np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])


def test_weld_merges_seam_split_vertices_and_keeps_order():
    # two triangles of a square whose shared edge is split (as ShapeNet does at UV seams)
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    wv, wf = weld_vertices(v, f, tolerance=0.0)
    assert wv.tolist() == [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    assert wf.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_weld_with_tolerance_moves_no_vertex():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1e-9, 0, 0]], float)
    f = np.array([[0, 1, 2], [3, 1, 2]])
    wv, wf = weld_vertices(v, f, tolerance=1e-7)
    assert len(wv) == 3 and wv[0].tolist() == [0, 0, 0]
    assert wf.tolist() == [[0, 1, 2], [0, 1, 2]]


def test_clean_drops_degenerate_duplicate_and_unreferenced():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [5, 5, 5]], float)
    f = np.array(
        [
            [0, 1, 2],
            [2, 1, 0],  # same vertex set, other winding: a duplicate
            [0, 0, 1],  # repeated index
            [0, 1, 3],  # collinear: zero area
        ]
    )
    cv, cf = clean_mesh(v, f)
    assert cf.tolist() == [[0, 1, 2]]
    assert cv.tolist() == [[0, 0, 0], [1, 0, 0], [0, 1, 0]]


def test_remove_duplicate_faces_keeps_first_winding():
    f = np.array([[1, 2, 3], [3, 2, 1], [2, 3, 1], [4, 5, 6]])
    assert remove_duplicate_faces(f).tolist() == [[1, 2, 3], [4, 5, 6]]


def test_remove_unreferenced_vertices():
    v = np.arange(15, dtype=float).reshape(5, 3)
    f = np.array([[4, 2, 0]])
    rv, rf = remove_unreferenced_vertices(v, f)
    assert rv.tolist() == [v[0].tolist(), v[2].tolist(), v[4].tolist()]
    assert rf.tolist() == [[2, 1, 0]]


@pytest.mark.parametrize(
    "vertices, faces, reason",
    [
        (np.zeros((3, 3)), np.zeros((0, 3), int), "empty"),
        (np.zeros((0, 3)), np.array([[0, 1, 2]]), "empty"),
        (np.eye(3), np.array([[0, 1, 3]]), "invalid_geometry"),
        (np.eye(3), np.array([[-1, 1, 2]]), "invalid_geometry"),
        (np.array([[0, 0, np.nan], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]), "invalid_geometry"),
        (np.array([[0, 0, np.inf], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]), "invalid_geometry"),
    ],
)
def test_validate_rejects_with_reason(vertices, faces, reason):
    with pytest.raises(GeometryError) as e:
        validate(vertices, faces)
    assert e.value.reason == reason and e.value.detail


def test_validate_ignores_nan_in_unreferenced_vertex():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [np.nan, 0, 0]])
    validate(v, np.array([[0, 1, 2]]))


def test_up_axis_permutations_are_proper_rotations():
    for perm in UP_AXIS_PERMUTATIONS.values():
        assert np.linalg.det(np.eye(3)[:, list(perm)]) == pytest.approx(1.0)


def test_canonical_frame_y_up_becomes_z_up_centred_unit():
    rng = np.random.default_rng(0)
    v = rng.random((50, 3)) * [1.0, 4.0, 2.0] + [10.0, -3.0, 7.0]  # tall in y
    c = to_canonical_frame(v, "y")
    lo, hi = c.min(0), c.max(0)
    assert np.allclose((lo + hi) / 2, 0, atol=1e-12)
    assert (hi - lo).max() == pytest.approx(1.0)
    assert np.argmax(hi - lo) == 2  # the tall axis is now z
    # new z is old y, new x old z, new y old x: each an increasing affine map of the source axis
    for new, old in ((2, 1), (0, 2), (1, 0)):
        assert np.corrcoef(c[:, new], v[:, old])[0, 1] == pytest.approx(1.0)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from(["x", "y", "z"]))
def test_canonical_frame_keeps_winding(seed, axis):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(12, 3)) * rng.uniform(0.1, 10, size=3)
    f = rng.integers(0, 12, size=(20, 3))
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    c = to_canonical_frame(v, axis)
    # rotate the source normals the same way: winding is kept iff they stay parallel, same sense
    n_src = normals(v, f)[:, list(UP_AXIS_PERMUTATIONS[axis])]
    n_dst = normals(c, f)
    dots = (n_src * n_dst).sum(1)
    big = np.linalg.norm(n_src, axis=1) > 1e-9
    assert (dots[big] > 0).all()


def test_canonical_frame_rejects_zero_extent():
    with pytest.raises(GeometryError) as e:
        to_canonical_frame(np.ones((4, 3)))
    assert e.value.reason == "invalid_geometry"


def test_face_areas():
    v = np.array([[0, 0, 0], [2, 0, 0], [0, 3, 0]], float)
    assert face_areas(v, np.array([[0, 1, 2]])).tolist() == [3.0]
