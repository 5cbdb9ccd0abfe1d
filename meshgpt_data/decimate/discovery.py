"""Finding the models of a source tree: a ShapeNetCore v2 root or a plain folder of meshes.

Nothing found here can stop a run: a path that is not a regular file (FIFO, socket, device, a
symlink to one), a name that cannot be a model id (not UTF-8, control characters) and two files
with the same id (``x.obj`` beside ``x.off``) become entries with a ``problem`` and a rejection
``reason``; they are recorded, never opened.
"""

from __future__ import annotations

import json
import os
import re
import stat
import warnings
from dataclasses import dataclass
from pathlib import Path

from ..formats.spec import category_problem, id_problem
from ..mesh.reading import MESH_SUFFIXES

SYNSET_RE = re.compile(r"^\d{8}$")
SHAPENET_MODEL_FILE = Path("models") / "model_normalized.obj"


@dataclass(frozen=True)
class ModelEntry:
    """One model to process. ``path`` is relative to the source root; ``problem`` says why the
    model cannot be read at all (it is then recorded with ``reason`` without being scheduled)."""

    id: str
    category: str
    path: str
    problem: str = ""
    reason: str = "missing"


class DiscoveryError(ValueError):
    pass


class SourceWarning(UserWarning):
    """The source tree is usable but probably not what the user meant (e.g. the parent of a
    ShapeNet root, where every model lands in one category)."""


def printable(name: str) -> str:
    """``name`` with bytes that are not UTF-8 (kept by Python as surrogates) written ``\\xNN``."""
    return os.fsencode(name).decode("utf-8", "backslashreplace")


def name_problem(model_id: str, category: str) -> str:
    """Why a discovered id/category cannot name a model (``""`` if it can)."""
    try:
        model_id.encode("utf-8")
        category.encode("utf-8")
    except UnicodeEncodeError:
        return f"the name {printable(model_id)!r} is not valid UTF-8"
    problem = id_problem(model_id)
    if problem:
        return f"the model id {model_id!r} {problem}"
    problem = category_problem(category)
    return f"the category {category!r} {problem}" if problem else ""


_FILE_KINDS = (
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISSOCK, "a socket"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
)


def file_problem(path: Path, rel: str) -> tuple[str, str]:
    """``(reason, problem)`` if ``path`` is not a regular file we may read, else ``("", "")``.

    Symlinks are followed; only what they point to counts. Never opens the file.
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        what = "a broken symlink" if os.path.islink(path) else "not found"
        return "missing", f"{rel} is {what}"
    except OSError as e:
        return "missing", f"{rel} cannot be examined: {e.strerror}"
    if stat.S_ISDIR(st.st_mode):
        return "missing", f"{rel} is a directory"
    if stat.S_ISREG(st.st_mode):
        return "", ""
    kind = next((k for test, k in _FILE_KINDS if test(st.st_mode)), "not a regular file")
    via = f" (a symlink to {os.path.realpath(path)})" if os.path.islink(path) else ""
    return "not_regular", f"{rel} is {kind}{via}, not a regular file"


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
        inner = sorted(p.name for p in root.iterdir() if p.is_dir() and _looks_like_shapenet(p))
        if inner:
            warnings.warn(
                f"{root} looks like the parent of a ShapeNet root ({inner[0]}/ holds synset "
                f"folders): every model lands in category {inner[0]!r} and no model gets a "
                f"fine-tuning split; pass {root / inner[0]} instead",
                SourceWarning,
                stacklevel=2,
            )
        if categories:
            wanted = set(categories)
            entries = [e for e in _discover_folder(root) if e.category in wanted]
        else:
            entries = _discover_folder(root)
    entries.sort(key=lambda e: e.id)
    return entries[:limit] if limit > 0 else entries


def _looks_like_shapenet(path: Path) -> bool:
    try:
        return is_shapenet_root(path)
    except OSError:
        return False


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
        if category_problem(category):  # e.g. a "/" in a taxonomy name: the synset id names it
            category = synset
        for model_dir in sorted((root / synset).iterdir()):
            if not model_dir.is_dir():
                continue
            model_id = f"{synset}/{model_dir.name}"
            rel = f"{model_id}/{SHAPENET_MODEL_FILE.as_posix()}"
            reason, problem = "missing", ""
            if name_problem(model_id, category):
                reason, problem = "bad_name", name_problem(model_id, category)
                model_id, rel = printable(model_id), printable(rel)
            elif not (model_dir / "models").is_dir():
                problem = "the model folder has no models/ subfolder"
            else:
                reason, problem = file_problem(model_dir / SHAPENET_MODEL_FILE, SHAPENET_MODEL_FILE.as_posix())
                reason = reason or "missing"
            entries.append(ModelEntry(model_id, category, rel, problem, reason))
    return entries


def _discover_folder(root: Path) -> list[ModelEntry]:
    by_id: dict[str, list[Path]] = {}
    for path in sorted(root.rglob("*")):
        if path.suffix.lower() in MESH_SUFFIXES:
            by_id.setdefault(path.relative_to(root).with_suffix("").as_posix(), []).append(path)
    entries = []
    for model_id, paths in by_id.items():
        rel = paths[0].relative_to(root)
        category = rel.parts[0] if len(rel.parts) > 1 else ""
        reason, problem = "missing", ""
        if name_problem(model_id, category):
            reason, problem = "bad_name", name_problem(model_id, category)
            model_id, category = printable(model_id), printable(category)
        elif len(paths) > 1:
            names = ", ".join(p.relative_to(root).as_posix() for p in paths)
            reason, problem = "ambiguous", f"{names} all map to model id {model_id!r}; keep one"
        else:
            reason, problem = file_problem(paths[0], rel.as_posix())
            reason = reason or "missing"
        entries.append(ModelEntry(model_id, category, printable(rel.as_posix()), problem, reason))
    return entries
