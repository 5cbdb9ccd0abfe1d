"""Finding the models of a source tree: a ShapeNetCore v2 root or a plain folder of meshes.

Nothing found here can stop a run: a path that is not a regular file (FIFO, socket, device, a
symlink to one), a name that cannot be a model id (not UTF-8, control characters), two files
with the same id (``x.obj`` beside ``x.off``), a folder that cannot be listed (``unreadable``)
and a symlinked folder leading back to one already walked (``linked_folder``) become entries
with a ``problem`` and a rejection ``reason``; they are recorded, never opened. Symlinked
folders are followed otherwise.
"""

from __future__ import annotations

import json
import os
import re
import stat
import warnings
from collections.abc import Callable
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
    #: Size and modification time of the mesh file when discovered (-1: not a regular file).
    size: int = -1
    mtime_ns: int = -1


#: ``progress(found, where)``: called by :func:`discover` as it walks (models found so far, the
#: folder it is in), at least once per folder of synsets or per 1,000 files.
DiscoveryProgress = Callable[[int, str], None]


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
    reason, problem, _ = examine_file(path, rel)
    return reason, problem


def examine_file(path: Path, rel: str) -> tuple[str, str, os.stat_result | None]:
    """:func:`file_problem` plus the file's ``stat`` (None when it has a problem)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        what = "a broken symlink" if os.path.islink(path) else "not found"
        return "missing", f"{rel} is {what}", None
    except PermissionError as e:
        return "unreadable", f"{rel} cannot be examined: {e.strerror}", None
    except OSError as e:
        return "missing", f"{rel} cannot be examined: {e.strerror}", None
    if stat.S_ISDIR(st.st_mode):
        return "missing", f"{rel} is a directory", None
    if stat.S_ISREG(st.st_mode):
        return "", "", st
    kind = next((k for test, k in _FILE_KINDS if test(st.st_mode)), "not a regular file")
    via = f" (a symlink to {os.path.realpath(path)})" if os.path.islink(path) else ""
    return "not_regular", f"{rel} is {kind}{via}, not a regular file", None


def _entry(model_id: str, category: str, rel: str, path: Path, shown: str) -> ModelEntry:
    """The entry of a mesh file at ``path`` (``shown``: its name in a problem text)."""
    reason, problem, st = examine_file(path, shown)
    if st is None:
        return ModelEntry(model_id, category, rel, problem, reason or "missing")
    return ModelEntry(model_id, category, rel, size=st.st_size, mtime_ns=st.st_mtime_ns)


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


def discover(
    root: str | Path,
    categories: tuple[str, ...] = (),
    limit: int = 0,
    progress: DiscoveryProgress | None = None,
) -> list[ModelEntry]:
    """List the models under ``root``, sorted by id.

    ShapeNetCore v2: ``<synset>/<model_id>/models/model_normalized.obj``, id
    ``<synset>/<model_id>``, category names from ``taxonomy.json``; ``categories`` filters by name,
    synonym or synset id (a synonym naming several synsets is an error listing them). Plain
    folder: every OBJ/PLY/OFF/STL/GLB below ``root``, id its relative path without suffix,
    category its first folder (or ``""``). ``limit`` > 0 keeps ``limit`` models spread over the
    categories (:func:`spread_limit`). ``progress``: see :data:`DiscoveryProgress`.
    """
    root = Path(root)
    if not root.is_dir():
        raise DiscoveryError(f"source {root} is not a directory")
    try:
        os.listdir(root)
    except OSError as e:
        raise DiscoveryError(f"cannot list the source folder {root}: {e.strerror}") from None
    progress = progress or (lambda found, where: None)
    if is_shapenet_root(root):
        entries = _discover_shapenet(root, categories, progress)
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
            entries = [e for e in _discover_folder(root, progress) if e.category in wanted]
        else:
            entries = _discover_folder(root, progress)
    entries.sort(key=lambda e: e.id)
    return spread_limit(entries, limit) if limit > 0 else entries


def spread_limit(entries: list[ModelEntry], limit: int) -> list[ModelEntry]:
    """``limit`` of ``entries`` (sorted by id) spread evenly over their categories.

    Round robin over the categories (in order of their first id): the first model of each, then
    the second of each, and so on; a category with fewer models drops out. The result is sorted
    by id. ``--limit 8`` over chairs, tables, benches and lamps takes two of each, not the first
    eight ids (which would all be of one category).
    """
    by_category: dict[str, list[ModelEntry]] = {}
    for e in entries:
        by_category.setdefault(e.category, []).append(e)
    queues = list(by_category.values())
    chosen: list[ModelEntry] = []
    depth = 0
    while len(chosen) < limit and queues:
        queues = [q for q in queues if depth < len(q)]
        for q in queues:
            if len(chosen) == limit:
                break
            chosen.append(q[depth])
        depth += 1
    return sorted(chosen, key=lambda e: e.id)


def _looks_like_shapenet(path: Path) -> bool:
    try:
        return is_shapenet_root(path)
    except OSError:
        return False


def resolve_categories(
    categories: tuple[str, ...], synsets: list[str], taxonomy: dict[str, list[str]]
) -> set[str]:
    """The synsets that ``categories`` (synset ids, names or synonyms, any case) name.

    A category's first taxonomy name wins over a synonym of another; a synonym listed by several
    synsets (ShapeNet's "phone": earphone 03261776 and telephone 04401088) is an error that lists
    the candidates, never a silent choice.
    """
    chosen = set()
    for c in categories:
        key = c.strip().lower()
        if key in synsets:
            chosen.add(key)
            continue
        primary = [s for s in synsets if taxonomy.get(s) and taxonomy[s][0].lower() == key]
        named = primary or [s for s in synsets if key in (n.lower() for n in taxonomy.get(s, []))]
        if len(named) > 1:
            candidates = "; ".join(f"{s} ({', '.join(taxonomy[s])})" for s in named)
            raise DiscoveryError(
                f"category {c!r} is ambiguous: it names {len(named)} synsets: {candidates}; "
                "pass the synset id (or the first name) of the one you mean"
            )
        if not named:
            known = ", ".join(f"{s} ({taxonomy.get(s, ['?'])[0]})" for s in synsets) or "none"
            raise DiscoveryError(f"unknown category {c!r}; this tree has: {known}")
        chosen.add(named[0])
    return chosen


def _read_folder(path: Path, shown: str) -> tuple[list[str], str]:
    """Sorted names in ``path``, or ``([], problem)`` when it cannot be listed, or listed but not
    entered (read permission without search permission: every name in it fails to ``stat``).
    ``shown``: the folder's name in the problem text."""
    try:
        names = sorted(os.listdir(path))
    except OSError as e:
        return [], f"cannot list the folder {shown}/: {e.strerror or e}"
    if names:
        try:  # lstat needs search permission on the folder only, not on a link's target
            os.lstat(path / names[0])
        except PermissionError as e:
            return [], f"cannot enter the folder {shown}/: {e.strerror}"
        except OSError:
            pass  # the entry vanished: the folder itself is fine
    return names, ""


def _discover_shapenet(
    root: Path, categories: tuple[str, ...], progress: DiscoveryProgress
) -> list[ModelEntry]:
    taxonomy = read_taxonomy(root)
    synsets = sorted(p.name for p in root.iterdir() if p.is_dir() and SYNSET_RE.match(p.name))
    if categories:
        chosen = resolve_categories(categories, synsets, taxonomy)
        synsets = [s for s in synsets if s in chosen]
    entries = []
    for synset in synsets:
        category = (taxonomy.get(synset) or [synset])[0]
        if category_problem(category):  # e.g. a "/" in a taxonomy name: the synset id names it
            category = synset
        progress(len(entries), synset)
        names, problem = _read_folder(root / synset, synset)
        if problem:
            entries.append(ModelEntry(synset, category, synset, problem, "unreadable"))
            continue
        for name in names:
            model_dir = root / synset / name
            try:
                if not stat.S_ISDIR(os.stat(model_dir).st_mode):
                    continue
            except PermissionError:
                pass  # a symlink into a folder that cannot be entered: recorded below
            except OSError:
                continue  # a broken link, or an entry that vanished
            if len(entries) % 1000 == 0:
                progress(len(entries), synset)
            model_id = f"{synset}/{name}"
            rel = f"{model_id}/{SHAPENET_MODEL_FILE.as_posix()}"
            if name_problem(model_id, category):
                entries.append(ModelEntry(
                    printable(model_id), category, printable(rel), name_problem(model_id, category), "bad_name"
                ))
                continue
            try:
                has_models = stat.S_ISDIR(os.stat(model_dir / "models").st_mode)
            except FileNotFoundError:
                has_models = False
            except OSError as e:  # the model folder itself cannot be entered
                problem = f"cannot read the folder {model_id}/: {e.strerror}"
                entries.append(ModelEntry(model_id, category, rel, problem, "unreadable"))
                continue
            if not has_models:
                entries.append(ModelEntry(model_id, category, rel, "the model folder has no models/ subfolder"))
                continue
            entries.append(_entry(model_id, category, rel, model_dir / SHAPENET_MODEL_FILE, SHAPENET_MODEL_FILE.as_posix()))
    progress(len(entries), "")
    return entries


def _walk_meshes(root: Path, progress: DiscoveryProgress) -> tuple[list[Path], list[ModelEntry]]:
    """Every path below ``root`` with a mesh suffix (sorted walk), and the folders that could not
    be walked, as entries with a problem.

    Real folders are walked first; symlinked folders afterwards, in the order they were met, so
    that a link never takes the place of the folder it points to. A folder reached a second time
    (a loop such as ``x/up -> ..``, or a second link to the same folder) is not entered again.
    """
    found: list[Path] = []
    problems: list[ModelEntry] = []
    seen: dict[tuple[int, int], str] = {}
    links: list[tuple[Path, str]] = []

    def folder_entry(rel: str, problem: str, reason: str) -> ModelEntry:
        category = rel.split("/")[0]  # a top-level folder is the category of what it holds
        return ModelEntry(printable(rel), printable(category), printable(rel), problem, reason)

    def walk(folder: Path, rel: str) -> None:
        try:
            st = os.stat(folder)
        except OSError as e:
            problems.append(folder_entry(rel, f"cannot read the folder {printable(rel)}/: {e.strerror}", "unreadable"))
            return
        key = (st.st_dev, st.st_ino)
        if key in seen:
            first = f"{printable(seen[key])}/" if seen[key] else "the source root"
            problems.append(folder_entry(
                rel, f"{printable(rel)}/ is a symlink to a folder already walked ({first}): not entered "
                "again (a loop, or a second path to the same files)", "linked_folder",
            ))
            return
        seen[key] = rel
        names, problem = _read_folder(folder, printable(rel))
        if problem:
            problems.append(folder_entry(rel, problem, "unreadable"))
            return
        for name in names:
            path = folder / name
            child = f"{rel}/{name}" if rel else name
            if Path(name).suffix.lower() in MESH_SUFFIXES:
                found.append(path)
                if len(found) % 1000 == 0:
                    progress(len(found), rel)
            try:
                is_dir = stat.S_ISDIR(os.stat(path).st_mode)
            except OSError:
                is_dir = False  # a broken link or an entry that vanished: examined as a file if named like one
            if is_dir and os.path.islink(path):
                links.append((path, child))
            elif is_dir:
                walk(path, child)

    walk(root, "")
    while links:
        walk(*links.pop(0))
    progress(len(found), "")
    return found, problems


def _discover_folder(root: Path, progress: DiscoveryProgress) -> list[ModelEntry]:
    paths, problems = _walk_meshes(root, progress)
    by_id: dict[str, list[Path]] = {}
    for path in paths:
        by_id.setdefault(path.relative_to(root).with_suffix("").as_posix(), []).append(path)
    entries = []
    for model_id, paths in by_id.items():
        rel = paths[0].relative_to(root)
        category = rel.parts[0] if len(rel.parts) > 1 else ""
        if name_problem(model_id, category):
            entries.append(ModelEntry(
                printable(model_id), printable(category), printable(rel.as_posix()),
                name_problem(model_id, category), "bad_name",
            ))
        elif len(paths) > 1:
            names = ", ".join(p.relative_to(root).as_posix() for p in paths)
            problem = f"{names} all map to model id {model_id!r}; keep one"
            entries.append(ModelEntry(model_id, category, rel.as_posix(), problem, "ambiguous"))
        else:
            entries.append(_entry(model_id, category, rel.as_posix(), paths[0], rel.as_posix()))
    taken = {e.id for e in entries}
    for e in problems:  # a folder named like a mesh file's id ("x/" beside "x.obj") keeps its record
        entries.append(e if e.id not in taken else ModelEntry(f"{e.id}@folder", e.category, e.path, e.problem, e.reason))
    return entries
