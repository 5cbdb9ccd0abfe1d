"""What processing one model produces; plain, picklable data passed from workers to the writer."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Variant:
    """One stored decimation variant.

    vertices : (V, 3) float32, canonical frame.
    faces : (F, 3) int32, counter-clockwise.
    """

    angle: float
    hausdorff: float
    vertices: np.ndarray
    faces: np.ndarray


@dataclass
class ModelResult:
    """A kept model (``reason == ""``, ``variants[0]`` selected) or a rejection with a reason,
    with the provenance the shard attributes ``sources`` and ``run_records`` store."""

    id: str
    category: str
    source: str
    reason: str = ""
    detail: str = ""
    source_faces: int = 0
    source_vertices: int = 0
    variants: list[Variant] = field(default_factory=list)
    #: Seconds per step (load, reorient, dissolve, variants, hausdorff, orient, total).
    timings: dict[str, float] = field(default_factory=dict)
    #: The source file as read: size in bytes, modification time, SHA-256 (-1/-1/"": not read).
    source_size: int = -1
    source_mtime_ns: int = -1
    source_sha256: str = ""
    #: too_many_faces under the paper's rule although a variant within delta has at most
    #: max_faces faces: that variant's {angle, faces, hausdorff}.
    within_delta: dict | None = None
    #: Set by the run that processed the model: its position in the index's runs, and the
    #: limits the model ran under.
    run: int = -1
    timeout: float = 0.0
    worker_memory: int = 0

    @property
    def kept(self) -> bool:
        return not self.reason

    def rejection(self) -> dict:
        r = {"id": self.id, "category": self.category, "reason": self.reason, "detail": self.detail}
        if self.within_delta is not None:
            r["within_delta"] = self.within_delta
        return r

    def source_record(self) -> dict:
        return {"id": self.id, "path": self.source, "size": self.source_size, "sha256": self.source_sha256}

    def run_record(self) -> dict:
        return {
            "id": self.id,
            "run": self.run,
            "mtime_ns": self.source_mtime_ns,
            "timeout": self.timeout,
            "worker_memory": self.worker_memory,
            "seconds": {k: round(v, 4) for k, v in self.timings.items()},
        }
