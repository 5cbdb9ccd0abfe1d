"""Finding the models of a source tree: a ShapeNetCore v2 root or a plain folder of meshes."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

from .reading import MESH_SUFFIXES

SYNSET_RE = re.compile(r"^\d{8}$")
SHAPENET_MODEL_FILE = Path("models") / "model_normalized.obj"


@dataclass(frozen=True)
class ModelEntry:
    """One model to process. ``path`` is relative to the source root; ``problem`` says why the
    model cannot be read at all (it is then recorded as ``missing`` without being scheduled)."""

    id: str
    category: str
    path: str
    problem: str = ""


class DiscoveryError(ValueError):
    pass


def is_shapenet_root(root: Path) -> bool:
    root = Path(root)
    return (root / "taxonomy.json").is_file() or any(
        p.is_dir() and SYNSET_RE.match(p.name) for p in root.iterdir()
    )


def read_taxonomy(root: Path) -> dict[str, list[str]]:
    """Synset id -> names (ShapeNet lists synonyms comma-separated; the first is the name)."""
    path = Path(root) / "taxonomy.json"
    if not path.is_file():
        return {}
    try:
        entries = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise DiscoveryError(f"{path} is unreadable: {e}") from e
    names: dict[str, list[str]] = {}
    for entry in entries:
        synset, name = entry.get("synsetId"), entry.get("name", "")
        if synset:
            names[synset] = [n.strip() for n in name.split(",") if n.strip()]
    return names


def discover(root: str | Path, categories: tuple[str, ...] = (), limit: int = 0) -> list[ModelEntry]:
    """List the models under ``root``, sorted by id.

    ShapeNetCore v2: ``<synset>/<model_id>/models/model_normalized.obj``, id
    ``<synset>/<model_id>``, category names from ``taxonomy.json``; ``categories`` filters by name,
    synonym or synset id. Plain folder: every OBJ/PLY/OFF/STL/GLB below ``root``, id its relative
    path without suffix, category its first folder (or ``""``). ``limit`` > 0 keeps the first
    ``limit`` ids.
    """
    root = Path(root)
    if not root.is_dir():
        raise DiscoveryError(f"source {root} is not a directory")
    if is_shapenet_root(root):
        entries = _discover_shapenet(root, categories)
    else:
        if categories:
            wanted = set(categories)
            entries = [e for e in _discover_folder(root) if e.category in wanted]
        else:
            entries = _discover_folder(root)
    entries.sort(key=lambda e: e.id)
    return entries[:limit] if limit > 0 else entries


def _discover_shapenet(root: Path, categories: tuple[str, ...]) -> list[ModelEntry]:
    taxonomy = read_taxonomy(root)
    synsets = sorted(p.name for p in root.iterdir() if p.is_dir() and SYNSET_RE.match(p.name))
    if categories:
        lookup: dict[str, str] = {}
        for synset in synsets:
            lookup[synset] = synset
            for name in taxonomy.get(synset, []):
                lookup.setdefault(name.lower(), synset)
        chosen = set()
        for c in categories:
            synset = lookup.get(c.lower())
            if synset is None:
                known = ", ".join(
                    f"{s} ({taxonomy.get(s, ['?'])[0]})" for s in synsets
                ) or "none"
                raise DiscoveryError(f"unknown category {c!r}; this tree has: {known}")
            chosen.add(synset)
        synsets = [s for s in synsets if s in chosen]
    entries = []
    for synset in synsets:
        category = (taxonomy.get(synset) or [synset])[0]
        for model_dir in sorted((root / synset).iterdir()):
            if not model_dir.is_dir():
                continue
            rel = f"{synset}/{model_dir.name}/{SHAPENET_MODEL_FILE.as_posix()}"
            problem = ""
            if not (model_dir / "models").is_dir():
                problem = "the model folder has no models/ subfolder"
            elif (model_dir / SHAPENET_MODEL_FILE).is_dir():
                problem = f"{SHAPENET_MODEL_FILE} is a directory"
            elif not (model_dir / SHAPENET_MODEL_FILE).is_file():
                problem = f"{SHAPENET_MODEL_FILE} not found"
            entries.append(ModelEntry(f"{synset}/{model_dir.name}", category, rel, problem))
    return entries


def _discover_folder(root: Path) -> list[ModelEntry]:
    entries = []
    seen: dict[str, str] = {}
    for path in sorted(root.rglob("*")):
        if path.suffix.lower() not in MESH_SUFFIXES:
            continue
        rel = path.relative_to(root)
        model_id = rel.with_suffix("").as_posix()
        if model_id in seen:
            raise DiscoveryError(
                f"two files map to model id {model_id!r}: {seen[model_id]} and {rel.as_posix()}"
            )
        seen[model_id] = rel.as_posix()
        category = rel.parts[0] if len(rel.parts) > 1 else ""
        problem = f"{rel.as_posix()} is a directory" if path.is_dir() else ""
        entries.append(ModelEntry(model_id, category, rel.as_posix(), problem))
    return entries
