"""Reading mesh files into plain arrays, and the full read-clean-normalise step.

Only geometry is read: OBJ groups, objects and materials are ignored and textures are never
loaded. Polygons are fan-triangulated by the loader (trimesh).
"""

from __future__ import annotations

import io
import logging
import os
import re
import stat
import struct
import warnings
from pathlib import Path

import numpy as np

from .geometry import GeometryError, clean_mesh, to_canonical_frame, validate

MESH_SUFFIXES = (".obj", ".ply", ".off", ".stl", ".glb")

logging.getLogger("trimesh").setLevel(logging.ERROR)


def mesh_files(root: str | Path) -> list[Path]:
    """The mesh files (:data:`MESH_SUFFIXES`, any case) under ``root``, recursively, sorted by
    their path relative to ``root``."""
    root = Path(root)
    files = (p for p in root.rglob("*") if p.suffix.lower() in MESH_SUFFIXES and p.is_file())
    return sorted(files, key=lambda p: p.relative_to(root).as_posix())


def read_regular_file(path: Path) -> bytes:
    """The bytes of ``path`` if it is a regular file (symlinks followed); a FIFO, socket or
    device is never read (it could block forever or never end): :class:`GeometryError`
    ``not_regular``. Opened non-blocking so that even a FIFO's open returns at once."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as e:
        raise GeometryError("unreadable", f"cannot open {path}: {e.strerror}") from e
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise GeometryError("not_regular", f"{path} is not a regular file")
        with os.fdopen(fd, "rb", closefd=False) as f:
            return f.read()
    except OSError as e:
        raise GeometryError("unreadable", f"cannot read {path}: {e.strerror}") from e
    finally:
        os.close(fd)


def count_faces(data: bytes, suffix: str) -> int | None:
    """A cheap lower bound on the triangles of a mesh file, without parsing it (None: unknown).

    OBJ: the ``f`` lines (a polygon is at least one triangle); PLY/OFF: the face count of the
    header; STL: the triangle count (binary header, or ``endfacet`` lines). A few ms per 100 MB.
    """
    if suffix == ".obj":
        return data.count(b"\nf ") + data.count(b"\nf\t") + int(data[:2] in (b"f ", b"f\t"))
    if suffix == ".ply":
        header = data[: data.find(b"end_header")] if b"end_header" in data[:65536] else b""
        match = re.search(rb"^element\s+face\s+(\d+)", header, re.M)
        return int(match.group(1)) if match else None
    if suffix == ".off":
        words: list[bytes] = []
        for line in data[:65536].splitlines():
            words += line.split(b"#", 1)[0].split()
            if len(words) >= 3:
                break
        words = words[1:] if words and words[0].endswith(b"OFF") else words
        try:
            return int(words[1])
        except (IndexError, ValueError):
            return None
    if suffix == ".stl":
        if len(data) >= 84:
            (n,) = struct.unpack("<I", data[80:84])
            if len(data) == 84 + 50 * n:
                return n
        return data.count(b"endfacet")
    return None


def read_mesh(path: str | Path, max_faces: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Read the triangles of a mesh file.

    Returns ``vertices : (V, 3) float64`` and ``faces : (F, 3) int64`` exactly as the file has
    them (no welding, no cleaning). ``max_faces`` > 0 rejects larger files (``too_large``),
    before parsing where :func:`count_faces` can tell. Raises :class:`GeometryError` with reason
    ``missing``, ``not_regular``, ``too_large``, ``empty``, ``unreadable`` or
    ``invalid_geometry``.
    """
    path = Path(path)
    if not path.exists():
        raise GeometryError("missing", f"{path} does not exist")
    if path.is_dir():
        raise GeometryError("missing", f"{path} is a directory, not a mesh file")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise GeometryError("unreadable", f"unsupported file type {suffix!r}")
    data = read_regular_file(path)
    if not data.strip():
        raise GeometryError("empty", "the file is empty")
    hint = "raise --max-source-faces to process it"
    counted = count_faces(data, suffix) if max_faces > 0 else None
    if counted is not None and counted > max_faces:
        raise GeometryError(
            "too_large", f"{counted} faces counted before loading > max_source_faces {max_faces}; {hint}"
        )
    try:
        with warnings.catch_warnings():
            # trimesh warns about UV oddities we do not use; keep the worker log readable
            warnings.simplefilter("ignore")
            loaded = _load(data, suffix)
    except GeometryError:
        raise
    except MemoryError:
        raise  # not the file's fault: the worker reports it as crashed
    except IndexError as e:
        raise GeometryError("invalid_geometry", f"face index out of range ({e})") from e
    except Exception as e:  # the loaders raise anything from ValueError to struct.error
        raise GeometryError("unreadable", f"{type(e).__name__}: {e}") from e
    faces = getattr(loaded, "faces", None)
    vertices = getattr(loaded, "vertices", None)
    if faces is None or vertices is None or len(faces) == 0:
        raise GeometryError("empty", "the file holds no faces")
    if max_faces > 0 and len(faces) > max_faces:
        raise GeometryError(
            "too_large", f"{len(faces)} triangles > max_source_faces {max_faces}; {hint}"
        )
    return np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)


_RELATIVE_FACE = re.compile(r"^f\s.*?(?:^|[\s/])-\d", re.M)


def absolute_obj_indices(text: str) -> str:
    """Rewrite OBJ face indices given relative to the end (``f -3 -2 -1``) as absolute ones.

    Valid OBJ (3ds Max and others write it), but trimesh resolves relative indices per group and
    fails on files with groups; the index is relative to the ``v``/``vt``/``vn`` lines read so far.
    """
    counts = {"v": 0, "vt": 0, "vn": 0}
    kinds = ("v", "vt", "vn")
    out = []
    for line in text.splitlines():
        head = line.split(None, 1)[0] if line.strip() else ""
        if head in counts:
            counts[head] += 1
        elif head == "f" and "-" in line:
            corners = []
            for corner in line.split()[1:]:
                parts = corner.split("/")
                for i, part in enumerate(parts[:3]):
                    if part.startswith("-"):
                        parts[i] = str(counts[kinds[i]] + 1 + int(part))
                corners.append("/".join(parts))
            line = "f " + " ".join(corners)
        out.append(line)
    return "\n".join(out) + "\n"


def _load(data: bytes, suffix: str):
    """Parse file bytes with trimesh; OBJ groups and materials ignored, textures never loaded."""
    import trimesh

    if suffix != ".obj":
        return trimesh.load(io.BytesIO(data), file_type=suffix[1:], force="mesh", process=False)
    # OBJ is text; stray non-UTF-8 bytes (seen in comments) must not cost a valid mesh.
    text = data.decode("utf-8", errors="replace")
    if "\x00" in text:
        raise GeometryError("unreadable", "binary data (NUL bytes) in an OBJ file")
    if _RELATIVE_FACE.search(text):
        text = absolute_obj_indices(text)
    return trimesh.load(
        io.BytesIO(text.encode("utf-8")),
        file_type="obj",
        force="mesh",
        process=False,
        skip_materials=True,
        maintain_order=True,
    )


def load_clean_mesh(
    path: str | Path,
    up_axis: str = "y",
    weld_tolerance: float = 1e-7,
    min_face_area: float = 1e-12,
    max_source_faces: int = 0,
) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Read, validate, clean and move a mesh to the canonical frame.

    Welding and the degenerate-area test run in canonical units (longest side 1). Returns
    ``vertices : (V, 3) float64``, ``faces : (F, 3) int64`` and the source ``(faces, vertices)``
    counts. Raises :class:`GeometryError` (``invalid_geometry`` when no face survives cleaning,
    ``too_large`` for a source with more than ``max_source_faces`` > 0 faces).
    """
    vertices, faces = read_mesh(path, max_source_faces)
    source_counts = (len(faces), len(vertices))
    validate(vertices, faces)
    # First in source units (exact duplicates), which also settles the bounding box, then in
    # canonical units with the configured tolerances.
    vertices, faces = clean_mesh(vertices, faces)
    if len(faces):
        vertices = to_canonical_frame(vertices, up_axis)
        vertices, faces = clean_mesh(vertices, faces, weld_tolerance, min_face_area)
    if len(faces) == 0:
        raise GeometryError("invalid_geometry", "every face is degenerate or a duplicate")
    # Cleaning can drop vertices that set the bounding box: renormalise so the frame is exact.
    vertices = to_canonical_frame(vertices, "z")
    return vertices, faces, source_counts
