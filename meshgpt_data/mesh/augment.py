"""The paper's online augmentation (appendix, "Augmentation"), as array functions.

Per-axis scale U(0.75, 1.25), back to the canonical frame (bbox centred, longest side 1), then a
jitter shift U(-0.1, 0.1) per axis, limited so that the mesh stays inside the unit box around
the origin. Decimation augmentation (another stored variant below delta) is chosen by the
loader; re-discretization is :func:`meshgpt_data.mesh.quantize.quantize_mesh`, the one canonical
implementation.
"""

from __future__ import annotations

import numpy as np

from .quantize import DEFAULT_LEVELS, face_adjacency, quantize_mesh


def augment_vertices(
    vertices: np.ndarray,
    rng: np.random.Generator,
    scale: tuple[float, float] = (0.75, 1.25),
    shift: float = 0.1,
) -> np.ndarray:
    """Scale, renormalise and shift a mesh in the canonical frame.

    Parameters
    ----------
    vertices : (V, 3) float, canonical frame.
    rng : numpy Generator (the only source of randomness: a seed reproduces the result).

    Returns ``(V, 3) float64`` with bounding box centred at the shift, longest side 1, inside
    [-0.5, 0.5]^3.
    """
    v = np.asarray(vertices, dtype=np.float64) * rng.uniform(scale[0], scale[1], size=3)
    lo, hi = v.min(axis=0), v.max(axis=0)
    extent = hi - lo
    v = (v - (lo + hi) / 2.0) / extent.max()
    room = (1.0 - extent / extent.max()) / 2.0  # how far each axis can move and stay inside
    t = np.clip(rng.uniform(-shift, shift, size=3), -room, room)
    return v + t


def augmented_tokens(
    vertices: np.ndarray,
    faces: np.ndarray,
    rng: np.random.Generator,
    levels: int = DEFAULT_LEVELS,
    drop: tuple[str, ...] = (),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Augment a float mesh and bring it to canonical tokens: ``(vertices, faces, adjacency)``.
    ``drop``: the spoiled faces to leave out, as the tokenized dataset's ``drop_faces``
    (:func:`~meshgpt_data.mesh.quantize.quantize_mesh`)."""
    q, f = quantize_mesh(augment_vertices(vertices, rng), faces, levels, drop)
    return q, f, face_adjacency(f)
