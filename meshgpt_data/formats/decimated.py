"""Reading a decimated dataset; the reader half of :mod:`meshgpt_data.formats.spec`.

Shards are read whole (one zarr call per array) and sliced in memory: a zarr call costs about a
millisecond, a numpy slice under a microsecond.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from .chunks import check_checksums, check_chunks
from .spec import (
    FORMAT_NAME,
    SHARD_ARRAYS,
    TOKENIZED_ARRAYS,
    TOKENIZED_FORMAT_NAME,
    FormatError,
    check_model_names,
    check_version,
    read_index,
)


@dataclass
class StoredVariant:
    """vertices : (V, 3) float32; faces : (F, 3) int32; angle in degrees (0 = original)."""

    angle: float
    hausdorff: float
    vertices: np.ndarray
    faces: np.ndarray
    selected: bool


@dataclass
class StoredModel:
    id: str
    category: str
    source: str
    source_faces: int
    source_vertices: int
    variants: list[StoredVariant]

    @property
    def selected(self) -> StoredVariant:
        return self.variants[0]


class Shard:
    """One shard: attributes on opening, arrays whole on first use."""

    def __init__(self, path: Path, expected_format: str = FORMAT_NAME):
        self.path = Path(path)
        self.specs = TOKENIZED_ARRAYS if expected_format == TOKENIZED_FORMAT_NAME else SHARD_ARRAYS
        try:
            group = zarr.open_group(str(self.path), mode="r", zarr_format=3)
            self.attrs: dict[str, Any] = dict(group.attrs)
            check_version(self.attrs, str(self.path), expected_format)
        except FormatError:
            raise
        except Exception as e:
            raise FormatError(f"shard {self.path} is unreadable: {type(e).__name__}: {e}") from e
        self._group = group
        # Ids become file paths (export): a hand-edited ``../escape`` must never be used.
        check_model_names(
            self.attrs.get("model_ids", []), self.attrs.get("model_categories", []), str(self.path)
        )
        self.ids: list[str] = list(self.attrs["model_ids"])

    def read(self, name: str) -> np.ndarray:
        """One array of the shard, read whole (for callers that need only a few); a missing or
        cut-short chunk file raises :class:`FormatError` (:mod:`.chunks`)."""
        check_chunks(self.path, [name], self.attrs.get("checksums", {}))
        return self._group[name][...]

    @cached_property
    def arrays(self) -> dict[str, np.ndarray]:
        """Every array of the shard, read whole on first use (and kept by this object)."""
        return self.read_arrays()

    def load(self, verify: bool = False) -> dict[str, np.ndarray]:
        """Read every array now into :attr:`arrays` (checked against the checksums if ``verify``)."""
        self.__dict__["arrays"] = self.read_arrays(verify)
        return self.arrays

    def read_arrays(self, verify: bool = False) -> dict[str, np.ndarray]:
        """Every array of the shard, read whole and not kept; ``verify`` checks each against its
        stored SHA-256 and raises :class:`FormatError` naming the first that differs. A missing
        or cut-short chunk file raises :class:`FormatError` either way (:mod:`.chunks`)."""
        check_chunks(self.path, [s.name for s in self.specs], self.attrs.get("checksums", {}))
        try:
            arrays = {s.name: self._group[s.name][...] for s in self.specs}
        except Exception as e:
            raise FormatError(f"shard {self.path} is unreadable: {type(e).__name__}: {e}") from e
        if verify:
            check_checksums(self.path, arrays, self.attrs.get("checksums", {}))
        return arrays

    def records(self) -> list:
        """Every model of the block (kept and rejected, id order) as a
        :class:`~meshgpt_data.formats.results.ModelResult` without meshes: reason, detail,
        source fingerprint and run record (version 2 shards; a version 1 shard gives ``[]``)."""
        from .results import ModelResult

        a = self.attrs
        if "sources" not in a:
            return []
        kept = {model_id: i for i, model_id in enumerate(self.ids)}
        rejected = {r["id"]: r for r in a["rejections"]}
        out = []
        for source, record in zip(a["sources"], a["run_records"]):
            model_id = source["id"]
            r = ModelResult(
                model_id, "", source["path"], source_size=source["size"],
                source_sha256=source["sha256"], source_mtime_ns=record["mtime_ns"],
                run=record["run"], timeout=record["timeout"], worker_memory=record["worker_memory"],
                timings=dict(record["seconds"]),
            )
            if model_id in kept:
                r.category = a["model_categories"][kept[model_id]]
            else:
                rej = rejected[model_id]
                r.category, r.reason, r.detail = rej["category"], rej["reason"], rej["detail"]
                r.within_delta = rej.get("within_delta")
            out.append(r)
        return out

    def results(self) -> list:
        """:meth:`records` with the meshes of the kept models: exactly what the shard was written
        from (the decimate stage uses it to carry models over into a rebuilt shard)."""
        from .results import Variant

        out = self.records()
        kept = {model_id: i for i, model_id in enumerate(self.ids)}
        for r in out:
            if r.id in kept:
                m = self.model(kept[r.id])
                r.source_faces, r.source_vertices = m.source_faces, m.source_vertices
                r.variants = [
                    Variant(float(np.float32(v.angle)), v.hausdorff, v.vertices.copy(), v.faces.copy())
                    for v in m.variants
                ]
        return out

    def model(self, i: int) -> StoredModel:
        a = self.arrays
        lo, hi = a["model_variant_offsets"][i], a["model_variant_offsets"][i + 1]
        vo, fo = a["variant_vertex_offsets"], a["variant_face_offsets"]
        variants = [
            StoredVariant(
                float(a["variant_angle"][n]),
                float(a["variant_hausdorff"][n]),
                a["vertices"][vo[n] : vo[n + 1]],
                a["faces"][fo[n] : fo[n + 1]],
                n == lo,
            )
            for n in range(lo, hi)
        ]
        return StoredModel(
            self.ids[i],
            self.attrs["model_categories"][i],
            self.attrs["model_sources"][i],
            int(a["model_source_faces"][i]),
            int(a["model_source_vertices"][i]),
            variants,
        )


class DecimatedDataset:
    """A decimated dataset: ``len``, access by position or id, iteration in shard order.

    >>> ds = DecimatedDataset("data/decimated")   # doctest: +SKIP
    >>> model = ds["03001627/1a2b..."]; model.selected.faces.shape   # doctest: +SKIP
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.index = read_index(self.path, FORMAT_NAME)
        self.shard_entries: list[dict] = self.index.get("shards", [])
        self._locations: list[tuple[int, int]] = []
        self._by_id: dict[str, int] = {}
        self._load_shard = lru_cache(maxsize=8)(self._open_shard)
        for s in range(len(self.shard_entries)):
            for i, model_id in enumerate(Shard(self._shard_path(s)).ids):
                self._by_id[model_id] = len(self._locations)
                self._locations.append((s, i))

    def _shard_path(self, s: int) -> Path:
        return self.path / self.shard_entries[s]["path"]

    def _open_shard(self, s: int) -> Shard:
        return Shard(self._shard_path(s))

    @property
    def complete(self) -> bool:
        return bool(self.index.get("complete"))

    @property
    def ids(self) -> list[str]:
        return list(self._by_id)

    def __len__(self) -> int:
        return len(self._locations)

    def __contains__(self, model_id: str) -> bool:
        return model_id in self._by_id

    def __getitem__(self, key: int | str) -> StoredModel:
        if isinstance(key, str):
            if key not in self._by_id:
                raise KeyError(f"no kept model {key!r} in {self.path}")
            key = self._by_id[key]
        s, i = self._locations[key]
        return self._load_shard(s).model(i)

    def __iter__(self) -> Iterator[StoredModel]:
        for s in range(len(self.shard_entries)):
            shard = self._load_shard(s)
            for i in range(len(shard.ids)):
                yield shard.model(i)

    @property
    def rejections(self) -> list[dict[str, str]]:
        shards = range(len(self.shard_entries))
        return [r for s in shards for r in Shard(self._shard_path(s)).attrs["rejections"]]


def read_model(dataset: str | Path, model_id: str) -> StoredModel:
    """A model's variants as numpy arrays (the selected one first)."""
    return DecimatedDataset(dataset)[model_id]
