"""Input features of MeshGPT's face-graph encoder, as torch functions over triangle soups.

MeshGPT (Siddiqui et al., CVPR 2024), Sec. 3.1 and appendix "Architecture": every face is a node
whose features are "the nine positionally encoded coordinates of its vertices, face normal, angles
between its edges, and area". The paper does not give the encoding or the scales; this module
follows the official release: NeRF-style sinusoids at 10 octave-spaced frequencies (the raw value
kept beside them), angles divided by pi, area multiplied by 1e3.

Everything here is a pure function of ``(..., 3, 3)`` float triangles, vectorised, no loops over
faces, so it runs unchanged on CPU and CUDA.
"""

from __future__ import annotations

import math

import torch

#: Scale of the area feature. A unit-size ShapeNet mesh of a few hundred faces has face areas of
#: ~1e-4..1e-1; times 1e3 they are ~0.1..100, the range the official release trained with.
AREA_SCALE = 1e3

#: Normal (3) + angles (3) + area (1): the features that are not coordinates.
GEOMETRY_FEATURES = 7


def dequantize(q: torch.Tensor, levels: int) -> torch.Tensor:
    """Bin centres of discretized coordinates, ``(q + 0.5) / levels - 0.5`` (float32).

    The torch twin of :func:`meshgpt_data.mesh.quantize.dequantize`: same formula, so the encoder sees
    exactly the coordinates the data pipeline means.

    Args:
        q: integer bin indices in ``0..levels - 1``, any shape.
        levels: bins per axis (128 in the paper).
    """
    return (q.to(torch.float32) + 0.5) / levels - 0.5


def positional_encoding(x: torch.Tensor, num_frequencies: int) -> torch.Tensor:
    """``[x, sin(2^k x), cos(2^k x) for k < num_frequencies]`` over the last axis.

    Frequencies 1, 2, 4, ... 2^(L-1) radians per unit; with L = 10 the fastest period is
    2 pi / 512 ~ 0.012, about 1.6 of the 128 bins, so neighbouring bins get distinct codes while
    the raw value keeps the coarse position.

    Shapes:
        x: ``(..., C)`` -> ``(..., C * (1 + 2 L))``, ordered ``[x, sin f0, cos f0, sin f1, ...]``
        with each block ``C`` wide.
    """
    freqs = 2.0 ** torch.arange(num_frequencies, device=x.device, dtype=x.dtype)  # (L,)
    angles = x[..., None, :] * freqs[:, None]  # (..., L, C)
    waves = torch.stack([angles.sin(), angles.cos()], dim=-2)  # (..., L, 2, C)
    return torch.cat([x, waves.flatten(-3)], dim=-1)  # (..., C + 2 L C)


def _edge_cross(triangles: torch.Tensor) -> torch.Tensor:
    """``(v1 - v0) x (v2 - v0)``: twice the area times the unit normal. ``(..., 3, 3)`` -> ``(..., 3)``."""
    v0, v1, v2 = triangles.unbind(-2)
    return torch.linalg.cross(v1 - v0, v2 - v0)


def face_normals(triangles: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Unit normals ``(v1 - v0) x (v2 - v0)``, following the winding; zero for degenerate faces.

    Shapes: ``(..., 3, 3)`` -> ``(..., 3)``.
    """
    cross = _edge_cross(triangles)
    return cross / cross.norm(dim=-1, keepdim=True).clamp_min(eps)


def face_areas(triangles: torch.Tensor) -> torch.Tensor:
    """Triangle areas, half the norm of the edge cross product. Shapes: ``(..., 3, 3)`` -> ``(...)``."""
    return 0.5 * _edge_cross(triangles).norm(dim=-1)


def face_angles(triangles: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Interior angle at each corner, in radians (they sum to pi). Shapes: ``(..., 3, 3)`` -> ``(..., 3)``.

    Angle ``i`` lies between the edges from corner ``i`` to the two other corners; degenerate
    (zero-length) edges give angle pi / 2 rather than NaN.
    """
    to_next = triangles.roll(-1, dims=-2) - triangles  # (..., 3, 3) corner i -> i + 1
    to_prev = triangles.roll(1, dims=-2) - triangles  # (..., 3, 3) corner i -> i - 1
    cos = (to_next * to_prev).sum(-1) / (to_next.norm(dim=-1) * to_prev.norm(dim=-1)).clamp_min(eps)
    return torch.arccos(cos.clamp(-1.0, 1.0))


def face_feature_dim(num_frequencies: int) -> int:
    """Width of :func:`face_features` rows: ``9 (1 + 2 L) + 7`` (196 for the paper's L = 10)."""
    return 9 * (1 + 2 * num_frequencies) + GEOMETRY_FEATURES


def face_features(triangles: torch.Tensor, num_frequencies: int) -> torch.Tensor:
    """The encoder's per-face input: encoded coordinates, normal, angles and area.

    Args:
        triangles: ``(N, 3, 3)`` float corner coordinates in the canonical frame (dequantized),
            corners in the face's stored order.
        num_frequencies: sinusoid octaves of the positional encoding (10 in the official code).

    Returns:
        ``(N, face_feature_dim(num_frequencies))`` float: ``[PE(9 coordinates), normal (3),
        angles / pi (3), area * AREA_SCALE (1)]``.
    """
    coords = triangles.flatten(-2)  # (N, 9) v0 xyz, v1 xyz, v2 xyz
    return torch.cat(
        [
            positional_encoding(coords, num_frequencies),  # (N, 9 (1 + 2 L))
            face_normals(triangles),  # (N, 3)
            face_angles(triangles) / math.pi,  # (N, 3)
            face_areas(triangles)[..., None] * AREA_SCALE,  # (N, 1)
        ],
        dim=-1,
    )
