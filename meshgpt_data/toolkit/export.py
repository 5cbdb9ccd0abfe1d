"""Exporting a decimated dataset as OBJ files plus a manifest, to look at in MeshLab/Blender."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..formats.decimated import DecimatedDataset
from ..formats.spec import TOKENIZED_FORMAT_NAME, FormatError, id_problem, read_index
from ..formats.tokenized import TokenizedDataset
from ..mesh.quantize import dequantize
from ..mesh.reading import obj_text


@dataclass
class ExportSummary:
    models: int
    files: int
    manifest: str


@dataclass
class _Item:
    id: str
    category: str
    selected: bool
    angle: float
    hausdorff: float
    vertices: np.ndarray  # as stored (float32, or integer for tokenized)
    faces: np.ndarray
    float_vertices: np.ndarray  # geometry to write as OBJ/PLY
    extra: dict


def _items(dataset: Path, variants: str) -> Iterator[_Item]:
    index = read_index(dataset)
    if index["format"] == TOKENIZED_FORMAT_NAME:
        ds = TokenizedDataset(dataset, variant="all" if variants == "all" else "selected")
        for mesh in ds:
            yield _Item(
                mesh.id, mesh.category, mesh.variant == "selected", mesh.angle, mesh.hausdorff,
                mesh.vertices, mesh.faces, dequantize(mesh.vertices, ds.levels),
                {"split": mesh.split, "levels": ds.levels},
            )
        return
    for model in DecimatedDataset(dataset):
        for v in model.variants if variants == "all" else model.variants[:1]:
            yield _Item(
                model.id, model.category, v.selected, v.angle, v.hausdorff, v.vertices, v.faces,
                v.vertices, {"source_faces": model.source_faces},
            )


def export_dataset(
    dataset: str | Path, out: str | Path, variants: str = "selected", format: str = "obj"
) -> ExportSummary:
    """Write every kept model's selected mesh (``variants="all"``: every stored variant).

    ``format``: ``obj`` / ``ply`` (canonical frame; a tokenized dataset's meshes dequantized to bin
    centres) or ``npz`` (the arrays exactly as stored: ``vertices`` (V, 3) and ``faces`` (F, 3);
    for a tokenized dataset the integer coordinates). Files: ``out/<id>.<ext>`` for the selected
    mesh, ``out/<id>.a<angle>.<ext>`` for other variants; ``out/manifest.jsonl`` has one JSON
    object per file.
    """
    if variants not in ("selected", "all"):
        raise ValueError("variants must be 'selected' or 'all'")
    if format not in ("obj", "ply", "npz"):
        raise ValueError("format must be obj, ply or npz")
    dataset, out = Path(dataset), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files, ids = 0, set()
    with open(out / "manifest.jsonl", "w", encoding="utf-8") as manifest:
        for item in _items(dataset, variants):
            ids.add(item.id)
            synset, _, model_id = item.id.rpartition("/")
            suffix = f".{format}" if item.selected else f".a{item.angle:g}.{format}"
            if id_problem(item.id):  # the readers check ids too; never write outside out
                raise FormatError(f"model id {item.id!r} is invalid ({id_problem(item.id)})")
            path = out / f"{item.id}{suffix}"
            path.parent.mkdir(parents=True, exist_ok=True)
            if format == "obj":
                header = f"meshgpt {item.id} angle={item.angle:g} hausdorff={item.hausdorff:.6g}"
                path.write_text(obj_text(item.float_vertices, item.faces, header), encoding="utf-8")
            elif format == "ply":
                import trimesh

                trimesh.Trimesh(item.float_vertices, item.faces, process=False).export(path)
            else:
                np.savez(path, vertices=item.vertices, faces=item.faces)
            files += 1
            record = {
                "id": item.id,
                "synset": synset,
                "model_id": model_id,
                "category": item.category,
                "variant": "selected" if item.selected else "augmentation",
                "angle": item.angle,
                "hausdorff": item.hausdorff,
                "faces": int(len(item.faces)),
                "vertices": int(len(item.vertices)),
                **item.extra,
                "path": path.relative_to(out).as_posix(),
            }
            manifest.write(json.dumps(record) + "\n")
    return ExportSummary(len(ids), files, str(out / "manifest.jsonl"))
