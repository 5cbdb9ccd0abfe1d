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
    """A kept model (``reason == ""``, ``variants[0]`` selected) or a rejection with a reason."""

    id: str
    category: str
    source: str
    reason: str = ""
    detail: str = ""
    source_faces: int = 0
    source_vertices: int = 0
    variants: list[Variant] = field(default_factory=list)
    #: Seconds per step (load, dissolve, variants, hausdorff); not stored in the dataset.
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def kept(self) -> bool:
        return not self.reason

    def rejection(self) -> dict[str, str]:
        return {"id": self.id, "category": self.category, "reason": self.reason, "detail": self.detail}
