"""Reading mesh files into plain arrays, and the full read-clean-normalise step.

Only geometry is read: OBJ groups, objects and materials are ignored and textures are never
loaded. OBJ text goes through :func:`prepare_obj_text` before trimesh parses it: indented lines
and tabs are read, relative indices are made absolute, a face using index 0 is invalid geometry,
and concave polygons are ear-clipped (mapbox_earcut); convex polygons are left to trimesh, which
fans them from their first corner.
"""

from __future__ import annotations

import hashlib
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


def read_regular_file(path: Path, fingerprint: dict | None = None) -> bytes:
    """The bytes of ``path`` if it is a regular file (symlinks followed); a FIFO, socket or
    device is never read (it could block forever or never end): :class:`GeometryError`
    ``not_regular``. Opened non-blocking so that even a FIFO's open returns at once.

    ``fingerprint``, if given, receives ``size``, ``mtime_ns`` (from the open file) and
    ``sha256`` (hex) of the bytes read: the provenance of what was processed.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as e:
        raise GeometryError("unreadable", f"cannot open {path}: {e.strerror}") from e
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise GeometryError("not_regular", f"{path} is not a regular file")
        with os.fdopen(fd, "rb", closefd=False) as f:
            data = f.read()
        if fingerprint is not None:
            fingerprint.update(
                size=len(data), mtime_ns=st.st_mtime_ns, sha256=hashlib.sha256(data).hexdigest()
            )
        return data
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


def looks_binary(data: bytes) -> bool:
    """True when the first 64 KiB of ``data`` are not text: over 10 % of them control bytes
    (other than tab, newline, carriage return, form feed) or bytes that are not UTF-8."""
    head = data[:65536]
    if not head:
        return False
    control = sum(head.count(bytes([b])) for b in range(32) if b not in (9, 10, 12, 13))
    invalid = head.decode("utf-8", errors="replace").count("\ufffd")
    return control + invalid > 0.1 * len(head)


def read_mesh(
    path: str | Path, max_faces: int = 0, fingerprint: dict | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Read the triangles of a mesh file.

    Returns ``vertices : (V, 3) float64`` and ``faces : (F, 3) int64`` exactly as the file has
    them (no welding, no cleaning). ``max_faces`` > 0 rejects larger files (``too_large``),
    before parsing where :func:`count_faces` can tell. Raises :class:`GeometryError` with reason
    ``missing``, ``not_regular``, ``too_large``, ``empty``, ``unreadable`` or
    ``invalid_geometry``. ``fingerprint``: see :func:`read_regular_file` (filled as soon as the
    bytes are read, so also for a file that is then rejected).
    """
    path = Path(path)
    if not path.exists():
        raise GeometryError("missing", f"{path} does not exist")
    if path.is_dir():
        raise GeometryError("missing", f"{path} is a directory, not a mesh file")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise GeometryError("unreadable", f"unsupported file type {suffix!r}")
    data = read_regular_file(path, fingerprint)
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
        if looks_binary(data):
            raise GeometryError("unreadable", f"binary data, not {suffix[1:].upper()} text or geometry")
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


#: Lines trimesh would not read as geometry: indented, or a tab after the keyword.
_NEEDS_NORMALIZING = re.compile(r"^[ \t]+\S|^(?:v|vt|vn|vp|f)\t", re.M)
_GEOMETRY_KEYWORDS = frozenset(("v", "vt", "vn", "vp", "f"))
#: A face line with a corner whose vertex index is 0 (OBJ counts from 1).
_ZERO_INDEX = re.compile(r"^f[ \t](?:[^\n]*?[ \t])?[+]?0+(?=[/ \t\r\n]|$)", re.M)
#: A face line with four or more corners.
_POLYGON = re.compile(r"^f(?:[ \t]+[^ \t\r\n]+){4,}[ \t]*\r?$", re.M)
_VERTEX = re.compile(r"^v[ \t]+(\S+)[ \t]+(\S+)[ \t]+(\S+)", re.M)


def normalize_obj_lines(text: str) -> str:
    """Strip the indentation of every line and write geometry lines (``v``, ``vt``, ``vn``,
    ``vp``, ``f``) with single spaces, so that ``v<TAB>1 2 3`` and ``  f 1 2 3`` are read."""
    out = []
    for line in text.splitlines():
        words = line.split()
        if words and words[0] in _GEOMETRY_KEYWORDS:
            out.append(" ".join(words))
        else:
            out.append(line.lstrip())
    return "\n".join(out) + "\n"


def obj_text(vertices: np.ndarray, faces: np.ndarray, header: str = "") -> str:
    """Wavefront OBJ text of a triangle mesh.

    vertices : (V, 3) float; faces : (F, 3) int, 0-based (written 1-based).
    """
    lines = [f"# {line}" for line in header.splitlines()]
    lines += [f"v {x:.7g} {y:.7g} {z:.7g}" for x, y, z in np.asarray(vertices, dtype=np.float64)]
    lines += [f"f {a} {b} {c}" for a, b, c in np.asarray(faces, dtype=np.int64) + 1]
    return "\n".join(lines) + "\n"


def prepare_obj_text(text: str) -> str:
    """OBJ text as trimesh must see it to read what the file means.

    Indented lines and tabs are normalized (:func:`normalize_obj_lines`), indices relative to the
    end are made absolute (:func:`absolute_obj_indices`), a face using vertex index 0 raises
    :class:`GeometryError` ``invalid_geometry`` (OBJ indices start at 1; trimesh would wrap it
    to the last vertex), and concave polygons are replaced by their ear-clipping triangulation
    (:func:`triangulate_concave_polygons`). Each step runs only where a fast search finds its
    case, so an ordinary triangle file is passed through untouched.
    """
    if _NEEDS_NORMALIZING.search(text):
        text = normalize_obj_lines(text)
    if _RELATIVE_FACE.search(text):
        text = absolute_obj_indices(text)
    zero = _ZERO_INDEX.search(text)
    if zero:
        line = text.count("\n", 0, zero.start()) + 1
        raise GeometryError(
            "invalid_geometry", f"the face on line {line} uses vertex index 0 (OBJ indices start at 1)"
        )
    if _POLYGON.search(text):
        text = triangulate_concave_polygons(text)
    return text


def polygon_is_convex(points: np.ndarray) -> np.ndarray:
    """Which polygons a fan from their first corner triangulates correctly.

    Parameters
    ----------
    points : (P, n, 3) float, the corners of P polygons of n corners each, in order.

    Returns ``(P,) bool``: True for convex polygons (every corner turns the same way about the
    polygon's Newell normal, within a relative 1e-9), for degenerate ones (zero normal), which
    no triangulation can improve, and for ones with NaN or Inf corners (left for validation to
    reject).
    """
    nxt = np.roll(points, -1, axis=1)
    prv = np.roll(points, 1, axis=1)
    normal = np.cross(points, nxt).sum(axis=1)  # (P, 3) Newell normal, length = 2 * area
    turn = np.einsum("pnk,pk->pn", np.cross(points - prv, nxt - points), normal)
    scale = (
        np.linalg.norm(points - prv, axis=2) * np.linalg.norm(nxt - points, axis=2)
        * np.linalg.norm(normal, axis=1)[:, None]
    )
    with np.errstate(invalid="ignore", over="ignore"):
        degenerate = ~(np.linalg.norm(normal, axis=1) > 0) | ~np.isfinite(points).all(axis=(1, 2))
        return degenerate | (turn >= -1e-9 * scale).all(axis=1)


def ear_clip(points: np.ndarray) -> np.ndarray:
    """Triangulate one simple polygon by ear clipping (mapbox_earcut), keeping its winding.

    Parameters
    ----------
    points : (n, 3) float, the corners in order.

    Returns ``(n - 2, 3) int64`` corner positions (fewer for a self-touching polygon). The polygon
    is projected onto the plane of its Newell normal; every triangle is wound like the polygon.
    """
    import mapbox_earcut

    normal = np.cross(points, np.roll(points, -1, axis=0)).sum(axis=0)
    axis = int(np.argmax(np.abs(normal)))
    u, v = [(1, 2), (2, 0), (0, 1)][axis]  # dropping the dominant axis keeps (u, v, axis) right-handed
    flat = np.ascontiguousarray(points[:, [u, v]], dtype=np.float64)
    if normal[axis] < 0:
        flat[:, 0] = -flat[:, 0]  # mirror so that the polygon is counter-clockwise in the plane
    tri = mapbox_earcut.triangulate_float64(flat, np.array([len(flat)], np.uint32))
    tri = tri.astype(np.int64).reshape(-1, 3)
    a, b, c = flat[tri[:, 0]], flat[tri[:, 1]], flat[tri[:, 2]]
    signed = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    tri[signed < 0] = tri[signed < 0][:, [0, 2, 1]]
    return tri


def triangulate_concave_polygons(text: str) -> str:
    """Replace every concave polygon line of OBJ text by the triangles of its ear clipping.

    trimesh fans a polygon from its first corner, which is right for a convex polygon and wrong
    for a concave one (an L-shaped cap fans into overlapping, inverted triangles). Convex
    polygons and lines this cannot resolve (an index out of range, unparsable coordinates) are
    left as they are, for trimesh to read or reject. Corner tokens (``v/vt/vn``) are kept.
    """
    try:
        vertices = np.array(_VERTEX.findall(text), dtype=np.float64).reshape(-1, 3)
    except ValueError:
        return text
    polygons: dict[int, list[tuple[re.Match, list[str], list[int]]]] = {}
    for match in _POLYGON.finditer(text):
        corners = match.group(0).split()[1:]
        try:
            index = [int(c.split("/", 1)[0]) - 1 for c in corners]
        except ValueError:
            continue
        if min(index) < 0 or max(index) >= len(vertices):
            continue
        polygons.setdefault(len(corners), []).append((match, corners, index))
    edits = []
    for group in polygons.values():
        points = vertices[np.array([index for _, _, index in group])]
        for (match, corners, _), convex, pts in zip(group, polygon_is_convex(points), points):
            if convex:
                continue
            tri = ear_clip(pts)
            lines = "\n".join("f " + " ".join(corners[i] for i in t) for t in tri)
            edits.append((match.start(), match.end(), lines))
    if not edits:
        return text
    edits.sort()
    parts, pos = [], 0
    for start, end, lines in edits:
        parts += [text[pos:start], lines]
        pos = end
    parts.append(text[pos:])
    return "".join(parts)


def _load(data: bytes, suffix: str):
    """Parse file bytes with trimesh; OBJ groups and materials ignored, textures never loaded."""
    import trimesh

    if suffix != ".obj":
        return trimesh.load(io.BytesIO(data), file_type=suffix[1:], force="mesh", process=False)
    # OBJ is text; stray non-UTF-8 bytes (seen in comments) must not cost a valid mesh.
    text = data.decode("utf-8", errors="replace")
    if "\x00" in text:
        raise GeometryError("unreadable", "binary data (NUL bytes) in an OBJ file")
    text = prepare_obj_text(text)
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
    fingerprint: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Read, validate, clean and move a mesh to the canonical frame.

    Welding and the degenerate-area test run in canonical units (longest side 1). Returns
    ``vertices : (V, 3) float64``, ``faces : (F, 3) int64`` and the source ``(faces, vertices)``
    counts. Raises :class:`GeometryError` (``invalid_geometry`` when no face survives cleaning,
    ``too_large`` for a source with more than ``max_source_faces`` > 0 faces). ``fingerprint``:
    see :func:`read_regular_file`.
    """
    vertices, faces = read_mesh(path, max_source_faces, fingerprint)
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
