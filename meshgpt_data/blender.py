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
    delimit: Iterable[str] = ("NORMAL",),
    use_dissolve_boundaries: bool = False,
    quad_method: str = "BEAUTY",
    ngon_method: str = "BEAUTY",
) -> Iterator[tuple[float, np.ndarray, np.ndarray]]:
    """Planar-decimate a mesh at each angle, every time starting from the given mesh.

    For each angle: ``bmesh.ops.dissolve_limit`` over all vertices and edges with
    ``angle_limit`` in radians, ``delimit`` and ``use_dissolve_boundaries`` as given (the Decimate
    modifier's defaults are ``{'NORMAL'}`` and ``False``), then ``bmesh.ops.triangulate`` with
    ``quad_method`` / ``ngon_method``.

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
