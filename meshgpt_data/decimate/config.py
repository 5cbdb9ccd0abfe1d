"""Configuration of the decimate stage, saved in every dataset's index for provenance."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from ..formats.limits import MAX_FACES

DEFAULT_ANGLES: tuple[float, ...] = tuple(float(a) for a in range(1, 61))
#: Settings that limit a run's resources, not what a model becomes: not part of a dataset's
#: identity (the index's ``config`` leaves them out), recorded per model instead, so that a
#: rerun may change them (and retries the models they failed, see RETRYABLE_REASONS).
RUN_LIMITS: tuple[str, ...] = ("timeout", "worker_memory")
#: Settings that choose which models a run covers: recorded in the index's ``config``, but a
#: rerun may change them (models it adds are processed, models it drops are removed).
MODEL_SELECTION: tuple[str, ...] = ("categories", "limit")
#: How a model's variant is selected (``selection``). "paper": the largest Hausdorff distance
#: below delta, then the model is kept only if that variant has at most max_faces faces (MeshGPT's
#: rule). "within-limit": the largest distance below delta among the variants with at most
#: max_faces faces, so a model is kept whenever any variant within delta fits.
SELECTION_RULES: tuple[str, ...] = ("paper", "within-limit")
#: The smallest worker memory cap accepted: a worker that imported bpy and pymeshlab maps ~1.3 GiB.
MIN_WORKER_MEMORY = 2 << 30


@dataclass(frozen=True)
class DecimateConfig:
    """Everything that decides what the decimate stage writes.

    Two runs with equal configs over the same source tree write the same dataset, whatever the
    worker count; a resumed run must use the config it started with.
    """

    #: Dissolve angles (degrees) of the planar decimation sweep; paper: alpha in [1, 60].
    angles: tuple[float, ...] = DEFAULT_ANGLES
    #: Hausdorff threshold delta, canonical units (longest side 1). The paper gives no number;
    #: 0.01 is what one public re-implementation used, a little above one 7-bit step (1/128).
    delta: float = 0.01
    #: A model is kept only if its selected variant has at most this many faces (paper: 800).
    max_faces: int = MAX_FACES
    #: The selection rule, one of :data:`SELECTION_RULES` (default: the paper's).
    selection: str = "paper"
    #: Vertical axis of the source files; it is rotated onto z (ShapeNet is Y-up).
    up_axis: str = "y"
    #: Vertices closer than this (canonical units) are welded before decimation.
    weld_tolerance: float = 1e-7
    #: Faces of this area or less (canonical units^2) are degenerate and dropped.
    min_face_area: float = 1e-12
    #: Make the cleaned source's winding consistent (per patch, the winding of more area wins)
    #: before decimating it; a consistently wound source is unchanged. See
    #: :func:`meshgpt_data.mesh.geometry.make_winding_consistent`.
    reorient_source: bool = True
    #: Blender limited dissolve (bmesh.ops.dissolve_limit). The Decimate modifier's defaults in
    #: bpy 4.5 (empty ``delimit``; only the ``mesh.dissolve_limited`` operator defaults to
    #: ``{'NORMAL'}``, which stops at every edge of inconsistent winding, so an inconsistently
    #: wound source barely decimates). Stored faces get the source's winding back afterwards.
    delimit: tuple[str, ...] = ()
    use_dissolve_boundaries: bool = False
    #: Triangulation of the dissolved n-gons (bmesh.ops.triangulate), one method for everything.
    quad_method: str = "BEAUTY"
    ngon_method: str = "BEAUTY"
    #: Hausdorff sampling, per direction: every vertex plus this many points, half on edges
    #: (length-weighted), half on faces (area-weighted).
    hausdorff_samples: int = 4000
    #: Seed of the Hausdorff sampling (fixed so that distances are reproducible).
    hausdorff_seed: int = 0
    #: Models per shard.
    shard_size: int = 256
    #: Seconds a model may take before it is recorded as ``timeout``.
    timeout: float = 300.0
    #: Source files with more faces than this are rejected (``too_large``) before Blender sees
    #: them; 0 = no limit. A 2M-face OBJ costs minutes and GBs per angle; a 200k-face one can
    #: outlast the 300 s timeout (docs/benchmarks.md).
    max_source_faces: int = 100_000
    #: Address-space cap of each worker process in bytes (RLIMIT_AS), so that a runaway
    #: allocation becomes ``crashed`` instead of calling the OOM killer; 0 = no cap.
    worker_memory: int = 8 << 30
    #: Restrict to these categories (names or synset ids); empty = all.
    categories: tuple[str, ...] = field(default=())
    #: Process at most this many models (after sorting by id); 0 = all.
    limit: int = 0

    def __post_init__(self) -> None:
        # Normalise types so that equal settings compare and hash equal (120 vs 120.0, lists).
        for name, kind in (("delta", float), ("weld_tolerance", float), ("min_face_area", float),
                           ("timeout", float), ("max_faces", int), ("hausdorff_samples", int),
                           ("hausdorff_seed", int), ("shard_size", int), ("limit", int),
                           ("max_source_faces", int), ("worker_memory", int)):
            object.__setattr__(self, name, kind(getattr(self, name)))
        object.__setattr__(self, "angles", tuple(float(a) for a in self.angles))
        object.__setattr__(self, "delimit", tuple(sorted(self.delimit)))
        object.__setattr__(self, "categories", tuple(self.categories))
        if not self.angles:
            raise ValueError("angles must not be empty")
        if any(not (0.0 < a <= 90.0) for a in self.angles):
            raise ValueError("dissolve angles must lie in (0, 90] degrees")
        if self.delta <= 0:
            raise ValueError("delta must be positive")
        if self.max_faces < 1:
            raise ValueError("max_faces must be at least 1")
        if self.up_axis not in ("x", "y", "z"):
            raise ValueError("up_axis must be x, y or z")
        if self.hausdorff_samples < 0:
            raise ValueError("hausdorff_samples must be >= 0")
        if self.shard_size < 1:
            raise ValueError("shard_size must be at least 1")
        if self.timeout <= 0:
            raise ValueError("timeout must be positive")
        if self.max_source_faces < 0:
            raise ValueError("max_source_faces must be >= 0 (0: no limit)")
        if self.worker_memory != 0 and self.worker_memory < MIN_WORKER_MEMORY:
            raise ValueError(
                f"worker_memory must be 0 (no cap) or at least {MIN_WORKER_MEMORY >> 20} MiB "
                "(Blender and pymeshlab alone map about 1.3 GiB)"
            )
        if self.quad_method not in ("BEAUTY", "FIXED", "ALTERNATE", "SHORT_EDGE", "LONG_EDGE"):
            raise ValueError(f"unknown quad_method {self.quad_method!r}")
        if self.selection not in SELECTION_RULES:
            raise ValueError(f"selection must be one of {', '.join(SELECTION_RULES)}, not {self.selection!r}")
        if self.ngon_method not in ("BEAUTY", "EAR_CLIP"):
            raise ValueError(f"unknown ngon_method {self.ngon_method!r}")
        unknown = set(self.delimit) - {"NORMAL", "MATERIAL", "SEAM", "SHARP", "UV"}
        if unknown:
            raise ValueError(f"unknown delimit {sorted(unknown)}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    def dataset_dict(self) -> dict[str, Any]:
        """What the index records as the dataset's ``config``: everything but :data:`RUN_LIMITS`."""
        return {k: v for k, v in self.to_dict().items() if k not in RUN_LIMITS}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "DecimateConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown config keys {sorted(unknown)}")
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kwargs)
