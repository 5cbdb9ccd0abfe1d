"""Blender planar (limited) dissolve sweep, through bpy's bmesh module.

Import this module only in worker processes: bpy keeps one scene per process, is not thread-safe,
prints from C onto file descriptor 1, and must be imported before pymeshlab (the two ship
different libembree4 builds).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator

import bpy  # noqa: I001  (bpy first: it sets up its bundled modules, bmesh among them)
import bmesh
import numpy as np
from mathutils.bvhtree import BVHTree

BLENDER_VERSION = bpy.app.version_string


def _mesh_from_arrays(vertices: np.ndarray, faces: np.ndarray) -> "bpy.types.Mesh":
    mesh = bpy.data.meshes.new("meshgpt_source")
    mesh.vertices.add(len(vertices))
    mesh.vertices.foreach_set("co", np.ascontiguousarray(vertices, dtype=np.float32).ravel())
    mesh.loops.add(faces.size)
    mesh.loops.foreach_set("vertex_index", np.ascontiguousarray(faces, dtype=np.int32).ravel())
    mesh.polygons.add(len(faces))
    mesh.polygons.foreach_set("loop_start", np.arange(0, faces.size, 3, dtype=np.int32))
    mesh.update()
    return mesh


def _triangles_of(mesh: "bpy.types.Mesh") -> tuple[np.ndarray, np.ndarray]:
    vertices = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", vertices)
    corners = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", corners)
    # After bmesh.ops.triangulate every polygon has three loops, stored consecutively.
    return vertices.reshape(-1, 3), corners.reshape(-1, 3)


def dissolve_sweep(
    vertices: np.ndarray,
    faces: np.ndarray,
    angles: Iterable[float],
    delimit: Iterable[str] = (),
    use_dissolve_boundaries: bool = False,
    quad_method: str = "BEAUTY",
    ngon_method: str = "BEAUTY",
) -> Iterator[tuple[float, np.ndarray, np.ndarray]]:
    """Planar-decimate a mesh at each angle, every time starting from the given mesh.

    For each angle: ``bmesh.ops.dissolve_limit`` over all vertices and edges with
    ``angle_limit`` in radians, ``delimit`` and ``use_dissolve_boundaries`` as given (in bpy 4.5
    the Decimate modifier's defaults are the empty set and ``False``; only the
    ``mesh.dissolve_limited`` operator defaults to ``{'NORMAL'}``), then ``bmesh.ops.triangulate``
    with ``quad_method`` / ``ngon_method``.

    Blender does not keep the source's orientation: where it joins faces of opposite winding
    (``delimit`` without ``'NORMAL'``) the n-gon takes one of them, and triangulating a
    strongly non-planar n-gon can fold triangles over. Settle the winding of what is kept with
    :class:`SourceSurface`.

    Parameters
    ----------
    vertices : (V, 3) float, a welded, cleaned mesh (Blender stores float32).
    faces : (F, 3) int

    Yields ``(angle, vertices : (V', 3) float32, faces : (F', 3) int32)`` per angle, in order.
    The output may hold degenerate or duplicate triangles; clean it before use.
    """
    delimit = set(delimit)
    source = _mesh_from_arrays(vertices, faces)
    scratch = bpy.data.meshes.new("meshgpt_variant")
    base = bmesh.new()
    try:
        base.from_mesh(source)
        for angle in angles:
            bm = base.copy()
            try:
                bmesh.ops.dissolve_limit(
                    bm,
                    angle_limit=math.radians(angle),
                    use_dissolve_boundaries=use_dissolve_boundaries,
                    verts=bm.verts[:],
                    edges=bm.edges[:],
                    delimit=delimit,
                )
                bmesh.ops.triangulate(
                    bm, faces=bm.faces[:], quad_method=quad_method, ngon_method=ngon_method
                )
                bm.to_mesh(scratch)
            finally:
                bm.free()
            v, f = _triangles_of(scratch)
            yield float(angle), v, f
    finally:
        base.free()
        # Orphan data would leak memory over thousands of models in one worker.
        bpy.data.meshes.remove(source)
        bpy.data.meshes.remove(scratch)


#: Barycentric coordinates of the points at which :class:`SourceSurface` looks up the source
#: under a face: the centroid and one point towards each corner.
ORIENTATION_POINTS = np.array(
    [[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]]
)


def _coplanar_opposite(normals: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """Faces that share their plane with a face of the opposite winding, ``(F,) bool``.

    The planes (unit normal up to sign, offset) are compared on grids of 1e-3 and 1e-4, twice,
    the second grid shifted by half a step, so that two planes closer than half a step always
    meet on one of them: a cheap, slightly generous filter that tells
    :meth:`SourceSurface.votes` where a source may be double-sided.
    """
    axis = np.abs(normals).argmax(axis=1)
    sign = np.sign(normals[np.arange(len(normals)), axis])
    sign[sign == 0] = 1.0
    plane = np.c_[normals * sign[:, None] / 1e-3, (normals * centroids).sum(axis=1) * sign / 1e-4]
    found = np.zeros(len(normals), dtype=bool)
    for shift in (0.0, 0.5):
        _, group = np.unique(np.floor(plane + shift).astype(np.int64), axis=0, return_inverse=True)
        group = group.reshape(-1)
        up = np.bincount(group, weights=sign > 0)
        down = np.bincount(group, weights=sign < 0)
        found |= (up[group] > 0) & (down[group] > 0)
    return found


class SourceSurface:
    """The cleaned source of a model as a Blender BVH tree, to give decimated faces its winding.

    Parameters
    ----------
    vertices : (V, 3) float, the cleaned source (canonical frame).
    faces : (F, 3) int, its triangles; their winding is the orientation to follow.
    tie_tolerance : source faces within this distance (canonical units) of the nearest one count
        as equally near (float32 noise on coincident geometry is ~1e-7).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, tie_tolerance: float = 1e-6):
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        tri = vertices[faces]
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        self.normals = normals / np.where(length > 0, length, 1.0)  # (F, 3) unit, 0 if degenerate
        self.normals_list = self.normals.tolist()
        self.two_sided = _coplanar_opposite(self.normals, tri.mean(axis=1)).tolist()
        self.tie_tolerance = float(tie_tolerance)
        self.tree = BVHTree.FromPolygons(vertices.tolist(), faces.tolist(), all_triangles=True)

    def votes(
        self, vertices: np.ndarray, faces: np.ndarray, reach: float = 0.05
    ) -> np.ndarray:
        """How well each face's winding agrees with the source surface under it, ``(F',) float``.

        At each of :data:`ORIENTATION_POINTS` of a face, the nearest source face is looked up;
        the point votes the cosine between the face's normal and its normal. Where that source
        face shares its plane with one of opposite winding, all source faces within
        ``tie_tolerance`` of the nearest distance are looked up and the point votes their mean
        cosine, or abstains (votes 0) if they face both ways (cosines above 0.5 and below
        -0.5): the source is double-sided there. A face's vote is the sum over its points: positive where the winding
        agrees, negative where it is opposite, 0 where nothing one-sided lies under it.

        ``reach`` only bounds the first search (a stored variant lies within delta of the
        source); a point farther from every source face is looked up again without a bound.
        """
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        tri = vertices[faces]
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = (normals / np.where(length > 0, length, 1.0)).tolist()
        points = np.einsum("kc,fcd->fkd", ORIENTATION_POINTS, tri).tolist()  # (F', K, 3)
        votes = np.zeros(len(faces))
        nearest, within, tol = self.tree.find_nearest, self.tree.find_nearest_range, self.tie_tolerance
        source_normals, two_sided = self.normals_list, self.two_sided
        # Plain Python in the loop: a BVH lookup costs ~1 us, a numpy call on 3 numbers more.
        for i, ((nx, ny, nz), face_points) in enumerate(zip(normals, points)):
            total = 0.0
            for p in face_points:
                hit = nearest(p, reach)
                if hit[2] is None:
                    hit = nearest(p)
                    if hit[2] is None:
                        continue
                if not two_sided[hit[2]]:
                    sx, sy, sz = source_normals[hit[2]]
                    total += nx * sx + ny * sy + nz * sz
                    continue
                cosines = []
                for h in within(p, hit[3] + tol) or [hit]:
                    sx, sy, sz = source_normals[h[2]]
                    cosines.append(nx * sx + ny * sy + nz * sz)
                if len(cosines) > 1 and max(cosines) > 0.5 and min(cosines) < -0.5:
                    continue  # double-sided here: no opinion
                total += sum(cosines) / len(cosines)
            votes[i] = total
        return votes

    def orient(self, vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
        """``faces`` with every face whose vote (:meth:`votes`) is negative reversed.

        A reversed face ``(a, b, c)`` becomes ``(a, c, b)`` (same first corner). Faces with no
        one-sided source under them keep the winding they have. Returns ``(faces : (F', 3)``
        same dtype``, number of faces reversed)``.
        """
        faces = np.asarray(faces)
        flip = self.votes(vertices, faces) < 0
        if not flip.any():
            return faces, 0
        out = faces.copy()
        out[flip] = out[flip][:, [0, 2, 1]]
        return out, int(flip.sum())
