"""Exporting a decimated dataset as OBJ files plus a manifest, to look at in MeshLab/Blender."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .dataset import DecimatedDataset


def obj_text(vertices: np.ndarray, faces: np.ndarray, header: str = "") -> str:
    """Wavefront OBJ text of a triangle mesh.

    vertices : (V, 3) float; faces : (F, 3) int, 0-based (written 1-based).
    """
    lines = [f"# {line}" for line in header.splitlines()]
    lines += [f"v {x:.7g} {y:.7g} {z:.7g}" for x, y, z in np.asarray(vertices, dtype=np.float64)]
    lines += [f"f {a} {b} {c}" for a, b, c in np.asarray(faces, dtype=np.int64) + 1]
    return "\n".join(lines) + "\n"


@dataclass
class ExportSummary:
    models: int
    files: int
    manifest: str


def export_dataset(dataset: str | Path, out: str | Path, variants: str = "selected") -> ExportSummary:
    """Write every kept model's selected variant (``variants="all"``: every stored variant).

    Files: ``out/<id>.obj`` for the selected variant and, with ``all``, ``out/<id>.a<angle>.obj``
    for the other variants; ``out/manifest.jsonl`` has one JSON object per file written.
    """
    if variants not in ("selected", "all"):
        raise ValueError("variants must be 'selected' or 'all'")
    ds = DecimatedDataset(dataset)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = 0
    models = 0
    with open(out / "manifest.jsonl", "w", encoding="utf-8") as manifest:
        for model in ds:
            models += 1
            synset, _, model_id = model.id.rpartition("/")
            chosen = model.variants if variants == "all" else model.variants[:1]
            for v in chosen:
                suffix = ".obj" if v.selected else f".a{v.angle:g}.obj"
                path = out / f"{model.id}{suffix}"
                path.parent.mkdir(parents=True, exist_ok=True)
                header = f"meshgpt {model.id} angle={v.angle:g} hausdorff={v.hausdorff:.6g}"
                path.write_text(obj_text(v.vertices, v.faces, header), encoding="utf-8")
                files += 1
                record = {
                    "id": model.id,
                    "synset": synset,
                    "model_id": model_id,
                    "category": model.category,
                    "variant": "selected" if v.selected else "augmentation",
                    "angle": v.angle,
                    "hausdorff": v.hausdorff,
                    "faces": int(len(v.faces)),
                    "vertices": int(len(v.vertices)),
                    "source_faces": model.source_faces,
                    "path": path.relative_to(out).as_posix(),
                }
                manifest.write(json.dumps(record) + "\n")
    return ExportSummary(models, files, str(out / "manifest.jsonl"))
