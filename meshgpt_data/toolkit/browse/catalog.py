"""What ``meshgpt-data browse`` shows: a source (decimated or tokenized dataset, or a folder of
mesh files) as one table of models, filtered and paged in numpy, and the meshes of one model.

The table (:class:`Catalog`) holds one row per model in columns (numpy arrays, strings as
Python lists): built once when the source opens, from whole-shard reads of the offset and
per-variant arrays (one zarr call per array per shard, no mesh data). A filter is a boolean mask
over the columns and a page a slice of its ``flatnonzero``: about a millisecond at 30,000 models
(``bench/bench_browse.py``). Meshes are read from the shards on demand, through the readers
(:class:`~meshgpt_data.formats.decimated.DecimatedDataset`, :class:`~meshgpt_data.formats.tokenized.TokenizedDataset`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...formats import spec as fmt

#: Rows per page the app accepts.
MAX_PER_PAGE = 500


@dataclass
class Catalog:
    """One row per model. ``faces``/``vertices``: of the selected (or only) mesh; ``angle``,
    ``hausdorff``: of the selected variant (NaN where the source has none)."""

    ids: list[str]
    categories: list[str]
    splits: list[str]
    faces: np.ndarray  # (M,) int64
    vertices: np.ndarray  # (M,) int64
    angle: np.ndarray  # (M,) float64
    hausdorff: np.ndarray  # (M,) float64
    variants: np.ndarray  # (M,) int64, stored meshes per model
    _category_codes: np.ndarray = field(init=False, repr=False)
    _split_codes: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.category_names = sorted(set(self.categories))
        self.split_names = sorted(set(s for s in self.splits if s))
        lookup = {c: i for i, c in enumerate(self.category_names)}
        self._category_codes = np.array([lookup[c] for c in self.categories], np.int32)
        lookup = {s: i for i, s in enumerate(self.split_names)}
        self._split_codes = np.array([lookup.get(s, -1) for s in self.splits], np.int32)
        self.row_of = {model_id: i for i, model_id in enumerate(self.ids)}

    def __len__(self) -> int:
        return len(self.ids)

    def select(
        self,
        category: str | None = None,
        split: str | None = None,
        min_faces: int | None = None,
        max_faces: int | None = None,
        min_angle: float | None = None,
        max_angle: float | None = None,
    ) -> np.ndarray:
        """Rows (int64, ascending) matching every filter given. An unknown category or split
        matches nothing."""
        keep = np.ones(len(self.ids), bool)
        if category:
            code = self.category_names.index(category) if category in self.category_names else -2
            keep &= self._category_codes == code
        if split:
            code = self.split_names.index(split) if split in self.split_names else -2
            keep &= self._split_codes == code
        if min_faces is not None:
            keep &= self.faces >= min_faces
        if max_faces is not None:
            keep &= self.faces <= max_faces
        # NaN angles (sources without angles) fail every comparison: an angle filter drops them
        if min_angle is not None:
            keep &= self.angle >= min_angle
        if max_angle is not None:
            keep &= self.angle <= max_angle
        return np.flatnonzero(keep)

    def row(self, i: int) -> dict:
        return {
            "row": int(i),
            "id": self.ids[i],
            "category": self.categories[i],
            "split": self.splits[i],
            "faces": int(self.faces[i]),
            "vertices": int(self.vertices[i]),
            "angle": _finite(self.angle[i]),
            "hausdorff": _finite(self.hausdorff[i]),
            "variants": int(self.variants[i]),
        }


def _finite(x: float) -> float | None:
    return None if math.isnan(x) else float(x)


@dataclass
class MeshView:
    """One mesh shown on a model page. vertices : (V, 3) float32, z up; faces : (F, 3) int32."""

    kind: str  # "original", "decimated", "quantized" or "sample"
    label: str
    vertices: np.ndarray
    faces: np.ndarray
    angle: float | None = None
    hausdorff: float | None = None  # the decimated view's distance to the original; none for the others


def encode_mesh(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """The wire format of the viewer: little-endian ``uint32 V, uint32 F``, then ``V * 3``
    float32 coordinates and ``F * 3`` uint32 indices."""
    v = np.ascontiguousarray(vertices, dtype="<f4")
    f = np.ascontiguousarray(faces, dtype="<u4")
    return np.array([len(v), len(f)], "<u4").tobytes() + v.tobytes() + f.tobytes()


def decode_mesh(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`encode_mesh` (for tests and tools)."""
    nv, nf = np.frombuffer(data[:8], "<u4")
    v = np.frombuffer(data[8 : 8 + 12 * nv], "<f4").reshape(-1, 3)
    f = np.frombuffer(data[8 + 12 * nv : 8 + 12 * nv + 12 * nf], "<u4").reshape(-1, 3)
    return v, f


class Source:
    """A browsable source: ``kind``, ``catalog``, ``rejections``, ``meshes(row, variant)``."""

    kind: str
    catalog: Catalog
    rejections: list[dict]
    has_variants = False

    def meshes(self, row: int, variant: int = 0) -> list[MeshView]:
        raise NotImplementedError

    def variant_rows(self, row: int) -> list[dict]:
        """Per stored variant of a model: ``angle``, ``hausdorff``, ``faces``, ``vertices``."""
        return []

    def model_rejections(self, row: int) -> list[dict]:
        """What was left out of a kept model (e.g. augmentation variants dropped by tokenize)."""
        return [
            {"stage": "tokenize", "reason": d.get("reason", "?"), "detail": f"augmentation variant at {d.get('angle', '?')}° dropped"}
            for d in getattr(self, "dropped", {}).get(self.catalog.ids[row], [])
        ]


def _original(source_root: Path | None, relative: str | None, up_axis: str) -> MeshView | None:
    """The cleaned original, read again from the source tree (not stored in the shards); None
    when the file is gone."""
    if source_root is None or not relative:
        return None
    from ...mesh.reading import load_clean_mesh

    try:
        v, f, _ = load_clean_mesh(source_root / relative, up_axis=up_axis)
    except Exception:  # noqa: BLE001  (a missing or changed source just shows no original)
        return None
    return MeshView("original", "original (source file, cleaned)", v.astype(np.float32), f.astype(np.int32), 0.0, 0.0)


class DecimatedSource(Source):
    kind = "decimated dataset"
    has_variants = True

    def __init__(self, path: Path):
        from ...formats.decimated import DecimatedDataset

        self.dataset = DecimatedDataset(path)
        self.source_root = Path(self.dataset.index["source_root"]) if self.dataset.index.get("source_root") else None
        self.up_axis = self.dataset.index.get("config", {}).get("up_axis", "y")
        ids, cats, sources, faces, verts, angle, haus, count = [], [], [], [], [], [], [], []
        self._variant_faces, self._variant_vertices, self._variant_angle, self._variant_haus = [], [], [], []
        self._first: list[np.ndarray] = []
        n_variants = 0
        from ...formats.decimated import Shard

        self.rejections = []
        for s in range(len(self.dataset.shard_entries)):
            shard = Shard(self.dataset._shard_path(s))
            self.rejections += [{**r, "stage": "decimate"} for r in shard.attrs["rejections"]]
            mvo = shard.read("model_variant_offsets")
            vfo = shard.read("variant_face_offsets")
            vvo = shard.read("variant_vertex_offsets")
            va = shard.read("variant_angle").astype(np.float64)
            vh = shard.read("variant_hausdorff").astype(np.float64)
            first = mvo[:-1]
            ids += shard.ids
            cats += shard.attrs["model_categories"]
            sources += shard.attrs["model_sources"]
            faces.append(np.diff(vfo)[first])
            verts.append(np.diff(vvo)[first])
            angle.append(va[first])
            haus.append(vh[first])
            count.append(np.diff(mvo))
            self._first.append(first + n_variants)
            self._variant_faces.append(np.diff(vfo))
            self._variant_vertices.append(np.diff(vvo))
            self._variant_angle.append(va)
            self._variant_haus.append(vh)
            n_variants += len(va)
        cat = lambda parts, dt: np.concatenate(parts).astype(dt) if parts else np.zeros(0, dt)  # noqa: E731
        self.sources = sources
        self.catalog = Catalog(
            ids, cats, [""] * len(ids), cat(faces, np.int64), cat(verts, np.int64),
            cat(angle, np.float64), cat(haus, np.float64), cat(count, np.int64),
        )
        self._first_all = cat(self._first, np.int64)
        self._vf = cat(self._variant_faces, np.int64)
        self._vv = cat(self._variant_vertices, np.int64)
        self._va = cat(self._variant_angle, np.float64)
        self._vh = cat(self._variant_haus, np.float64)

    def variant_rows(self, row: int) -> list[dict]:
        lo = int(self._first_all[row])
        return [
            {"angle": float(self._va[n]), "hausdorff": float(self._vh[n]), "faces": int(self._vf[n]), "vertices": int(self._vv[n])}
            for n in range(lo, lo + int(self.catalog.variants[row]))
        ]

    def meshes(self, row: int, variant: int = 0) -> list[MeshView]:
        from ...mesh.quantize import dequantize, quantize_mesh

        model = self.dataset[row]
        chosen = model.variants[variant]
        views = []
        original = _original(self.source_root, self.sources[row], self.up_axis)
        if original is not None:
            views.append(original)
        label = "decimated (selected)" if variant == 0 else "decimated (augmentation variant)"
        views.append(MeshView("decimated", f"{label}, {chosen.angle:g}°", chosen.vertices, chosen.faces, chosen.angle, chosen.hausdorff))
        q, qf = quantize_mesh(chosen.vertices, chosen.faces, 128)
        views.append(MeshView("quantized", "quantized (computed here, 128 levels)", dequantize(q, 128).astype(np.float32), qf.astype(np.int32), chosen.angle))
        return views


class TokenizedSource(Source):
    kind = "tokenized dataset"
    has_variants = True

    def __init__(self, path: Path):
        from ...formats.tokenized import TokenizedDataset

        self.dataset = TokenizedDataset(path, variant="all")
        ds = self.dataset
        self.levels = ds.levels
        face_counts, vertex_counts, angles, hausdorffs = [], [], [], []
        for shard in ds._shards:
            face_counts.append(np.diff(shard.read("mesh_face_offsets")))
            vertex_counts.append(np.diff(shard.read("mesh_vertex_offsets")))
            angles.append(shard.read("mesh_angle").astype(np.float64))
            hausdorffs.append(shard.read("mesh_hausdorff").astype(np.float64))
        cat = lambda parts, dt: np.concatenate(parts).astype(dt) if parts else np.zeros(0, dt)  # noqa: E731
        self._mf, self._mv = cat(face_counts, np.int64), cat(vertex_counts, np.int64)
        self._ma, self._mh = cat(angles, np.float64), cat(hausdorffs, np.float64)
        first = ds._model_first
        self.catalog = Catalog(
            list(ds.model_ids), list(ds.model_categories), [fmt.SPLITS[c] for c in ds.model_split],
            self._mf[first], self._mv[first], self._ma[first], self._mh[first], ds._model_count.astype(np.int64),
        )
        # the originals and the decimate stage's rejections: through the decimated dataset this
        # was made from, if it is still there
        self._decimated = None
        try:
            from ...formats.decimated import DecimatedDataset

            self._decimated = DecimatedDataset(Path(ds.index["source"]))
        except Exception:  # noqa: BLE001  (moved or deleted: no originals shown)
            self._decimated = None
        earlier = self._decimated.rejections if self._decimated is not None else []
        self.dropped: dict[str, list[dict]] = {}
        for shard in ds._shards:
            for d in shard.attrs.get("dropped_variants", []):
                self.dropped.setdefault(d["id"], []).append(d)
        self.rejections = [{**r, "stage": "tokenize"} for r in ds.rejections] + [{**r, "stage": "decimate"} for r in earlier]

    def variant_rows(self, row: int) -> list[dict]:
        lo = int(self.dataset._model_first[row])
        return [
            {"angle": float(self._ma[g]), "hausdorff": float(self._mh[g]), "faces": int(self._mf[g]), "vertices": int(self._mv[g])}
            for g in range(lo, lo + int(self.catalog.variants[row]))
        ]

    def meshes(self, row: int, variant: int = 0) -> list[MeshView]:
        from ...mesh.quantize import dequantize

        mesh = self.dataset.mesh(int(self.dataset._model_first[row]) + variant)
        views = []
        d = self._decimated
        if d is not None and mesh.id in d:
            decimated_row = d._by_id[mesh.id]
            s, i = d._locations[decimated_row]
            shard = d._load_shard(s)
            up_axis = d.index.get("config", {}).get("up_axis", "y")
            root = Path(d.index["source_root"]) if d.index.get("source_root") else None
            original = _original(root, shard.attrs["model_sources"][i], up_axis)
            if original is not None:
                views.append(original)
        label = "selected" if mesh.variant == "selected" else "augmentation variant"
        views.append(MeshView("decimated", f"decimated ({label}, before discretization), {mesh.angle:g}°", mesh.float_vertices, mesh.float_faces, mesh.angle, mesh.hausdorff))
        views.append(MeshView("quantized", f"quantized ({self.levels} levels, stored tokens)", dequantize(mesh.vertices, self.levels).astype(np.float32), mesh.faces, mesh.angle))
        return views


class FolderSource(Source):
    """Mesh files under a folder (e.g. ``meshgpt-model sample`` output), z up. A first-level
    subfolder is the category. Face and vertex counts come from ``manifest.jsonl`` files where
    they list the file, otherwise from reading the file once when the folder opens."""

    kind = "folder of meshes"

    def __init__(self, path: Path, up_axis: str = "z"):
        from ...mesh.geometry import UP_AXIS_PERMUTATIONS
        from ...mesh.reading import mesh_files, read_mesh

        if up_axis not in UP_AXIS_PERMUTATIONS:
            raise ValueError(f"up_axis must be one of x, y, z, not {up_axis!r}")
        self.root = Path(path)
        self.permutation = list(UP_AXIS_PERMUTATIONS[up_axis])
        self.files = mesh_files(self.root)
        known: dict[str, tuple[int, int]] = {}
        for manifest in self.root.rglob("manifest.jsonl"):
            for line in manifest.read_text(encoding="utf-8", errors="replace").splitlines():
                try:
                    rec = json.loads(line)
                    rel = (manifest.parent / rec["file"]).relative_to(self.root).as_posix()
                    known[rel] = (int(rec["faces"]), int(rec["vertices"]))
                except (ValueError, KeyError, TypeError):
                    continue
        ids, cats, faces, verts = [], [], [], []
        self.rejections = []
        kept = []
        for p in self.files:
            rel = p.relative_to(self.root).as_posix()
            counts = known.get(rel)
            if counts is None:
                try:
                    v, f = read_mesh(p)
                    counts = (len(f), len(v))
                except Exception as e:  # noqa: BLE001  (listed as a rejection with its reason)
                    reason = getattr(e, "reason", "unreadable")
                    self.rejections.append({"id": rel, "category": "", "reason": reason, "detail": str(getattr(e, "detail", e)), "stage": "read"})
                    continue
            kept.append(p)
            ids.append(rel)
            parts = rel.split("/")
            cats.append(parts[0] if len(parts) > 1 else "")
            faces.append(counts[0])
            verts.append(counts[1])
        self.files = kept
        n = len(ids)
        self.catalog = Catalog(
            ids, cats, [""] * n, np.array(faces, np.int64), np.array(verts, np.int64),
            np.full(n, np.nan), np.full(n, np.nan), np.ones(n, np.int64),
        )

    def meshes(self, row: int, variant: int = 0) -> list[MeshView]:
        from ...mesh.reading import read_mesh

        v, f = read_mesh(self.files[row])
        return [MeshView("sample", "mesh file", v[:, self.permutation].astype(np.float32), f.astype(np.int32))]


def open_source(path: str | Path, up_axis: str = "z") -> Source:
    """A decimated or tokenized dataset (by its ``index.json``) or a folder of mesh files.

    Raises :class:`~meshgpt_data.formats.spec.FormatError` for a dataset this code cannot read and
    ``FileNotFoundError`` for a path that is not a folder.
    """
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{path} is not a folder")
    if (path / fmt.INDEX_FILE).is_file():
        index = fmt.read_index(path)
        if index["format"] == fmt.TOKENIZED_FORMAT_NAME:
            return TokenizedSource(path)
        if index["format"] == fmt.FORMAT_NAME:
            return DecimatedSource(path)
        raise fmt.FormatError(f"{path}: cannot browse a {index['format']!r} dataset")
    return FolderSource(path, up_axis)
