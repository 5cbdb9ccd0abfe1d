"""Symmetric Hausdorff distance between a mesh and its decimated variants, with pymeshlab.

pymeshlab's ``get_hausdorff_distance`` is one-sided and, with face sampling on, draws its samples
from a process-wide random generator: the same pair measured twice, or by another worker after
other models, gives slightly different numbers, which would make the dataset depend on the worker
count. So the samples are drawn here, from a generator seeded per call, and handed to pymeshlab as
point clouds whose every point is measured (vertex sampling with ``samplenum`` = point count,
uncapped ``maxdist``). Each direction samples every vertex plus ``samples`` points, half on edges
(length-weighted) and half on faces (area-weighted), i.e. vertex + edge + face sampling.

Planar dissolve keeps the surviving vertices in place, so the largest error is almost always at a
removed vertex of the original: the original's vertices alone give a cheap lower bound, and a
variant whose bound is already >= delta needs no further measurement.
"""

from __future__ import annotations

import numpy as np
import pymeshlab

PYMESHLAB_VERSION = getattr(pymeshlab, "__version__", "unknown")


def surface_samples(
    vertices: np.ndarray, faces: np.ndarray, count: int, seed: int
) -> np.ndarray:
    """``count`` points on the edges and faces of a mesh, ``(count, 3) float64``.

    Half lie on the unique edges (probability proportional to length), half on the faces
    (proportional to area, uniform barycentric). Deterministic for a seed.
    """
    rng = np.random.default_rng(seed)
    v = np.asarray(vertices, dtype=np.float64)
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    edges = np.unique(edges, axis=0)
    n_edge = count // 2
    n_face = count - n_edge
    e0, e1 = v[edges[:, 0]], v[edges[:, 1]]
    lengths = np.linalg.norm(e1 - e0, axis=1)
    tri = v[faces]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    parts = []
    if n_edge and lengths.sum() > 0:
        pick = rng.choice(len(edges), n_edge, p=lengths / lengths.sum())
        t = rng.random((n_edge, 1))
        parts.append(e0[pick] + t * (e1[pick] - e0[pick]))
    if n_face and areas.sum() > 0:
        pick = rng.choice(len(faces), n_face, p=areas / areas.sum())
        r = rng.random((n_face, 2))
        flip = r.sum(axis=1) > 1.0  # fold the unit square onto the triangle
        r[flip] = 1.0 - r[flip]
        a, b, c = tri[pick, 0], tri[pick, 1], tri[pick, 2]
        parts.append(a + r[:, :1] * (b - a) + r[:, 1:] * (c - a))
    return np.concatenate(parts) if parts else np.empty((0, 3))


class HausdorffMeter:
    """Measures variants of one reference mesh; the reference and its samples are built once.

    Parameters
    ----------
    vertices : (V, 3) float, the cleaned original in canonical units.
    faces : (F, 3) int
    samples : edge + face samples per direction (besides every vertex).
    seed : sampling seed.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, samples: int, seed: int):
        self.samples = samples
        self.seed = seed
        self.ms = pymeshlab.MeshSet()
        self.ms.add_mesh(pymeshlab.Mesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int32)))
        self.reference_id = self.ms.current_mesh_id()
        self.ms.add_mesh(pymeshlab.Mesh(np.asarray(vertices, np.float64)))
        self.reference_vertices_id = self.ms.current_mesh_id()
        self.reference_samples_id = None
        if samples:
            points = surface_samples(vertices, faces, samples, seed)
            if len(points):
                self.ms.add_mesh(pymeshlab.Mesh(points))
                self.reference_samples_id = self.ms.current_mesh_id()

    def _max_distance(self, points_id: int, target_id: int) -> float:
        n = self.ms.mesh(points_id).vertex_number()
        result = self.ms.get_hausdorff_distance(
            sampledmesh=points_id,
            targetmesh=target_id,
            savesample=False,
            samplevert=True,
            sampleedge=False,
            samplefauxedge=False,
            sampleface=False,
            samplenum=n,
            maxdist=pymeshlab.PercentageValue(100),
        )
        return float(result["max"])

    def _add(self, mesh: pymeshlab.Mesh) -> int:
        self.ms.add_mesh(mesh)
        return self.ms.current_mesh_id()

    def _drop(self, *ids: int) -> None:
        for i in ids:
            self.ms.set_current_mesh(i)
            self.ms.delete_current_mesh()

    def distance(self, vertices: np.ndarray, faces: np.ndarray, stop_at: float = np.inf) -> float:
        """Symmetric Hausdorff distance of a variant to the reference.

        If the reference's vertices alone are already ``stop_at`` or farther from the variant,
        that lower bound is returned at once (the caller only needs to know it is too far).

        Parameters
        ----------
        vertices : (V, 3) float
        faces : (F, 3) int
        """
        v = np.asarray(vertices, np.float64)
        variant_id = self._add(pymeshlab.Mesh(v, np.asarray(faces, np.int32)))
        ids = [variant_id]
        try:
            d = self._max_distance(self.reference_vertices_id, variant_id)
            if d >= stop_at:
                return d
            if self.reference_samples_id is not None:
                d = max(d, self._max_distance(self.reference_samples_id, variant_id))
            points = v
            if self.samples:
                points = np.concatenate([v, surface_samples(v, faces, self.samples, self.seed)])
            points_id = self._add(pymeshlab.Mesh(points))
            ids.append(points_id)
            return max(d, self._max_distance(points_id, self.reference_id))
        finally:
            self._drop(*ids)
