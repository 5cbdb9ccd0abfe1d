"""Reading a tokenized dataset: ``len``, access by position or id, shard-order iteration, filters.

A shard's arrays are opened whole on first use and kept in a bounded cache (a byte budget, least
recently used shard evicted first); every mesh is then a handful of numpy slices. Uncompressed
shards (the tokenize default) are memory-mapped, so opening one reads nothing; compressed ones are
read whole (one zarr call per array). One zarr call per mesh would cost about a millisecond.

Random order over the whole dataset with a cache smaller than the dataset re-reads a shard on
most accesses (the hit rate is about budget / dataset size): :meth:`TokenizedDataset.block_order`
gives a random order that visits a few shards at a time, so each shard is read once per epoch.
"""

from __future__ import annotations

import json
import mmap
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .chunks import check_checksums, check_chunks
from .decimated import Shard
from .spec import SPLITS, TOKENIZED_FORMAT_NAME, VARIANT_KINDS, read_index


@dataclass
class TokenizedMesh:
    """One stored mesh (a model's selected variant or one of its augmentation variants).

    vertices : (V, 3) uint8 (uint16 when levels > 256), discretized, sorted z, y, x.
    faces : (F, 3) int32, canonical order.
    adjacency : (E, 2) int32, pairs of faces sharing an edge, i < j.
    float_vertices : (Vf, 3) float32 and float_faces : (Ff, 3) int32, the mesh before
    discretization, for online augmentation.
    """

    id: str
    category: str
    split: str
    variant: str
    angle: float
    hausdorff: float
    vertices: np.ndarray
    faces: np.ndarray
    adjacency: np.ndarray
    float_vertices: np.ndarray
    float_faces: np.ndarray


#: Default byte budget of a dataset's shard cache (per process: each DataLoader worker has its own).
DEFAULT_CACHE_BYTES = 256 << 20


class ShardCache:
    """The arrays of recently used shards, at most ``budget`` bytes (least recently used evicted
    first; the shard just read is always kept, even if it alone is larger)."""

    def __init__(self, budget: int = DEFAULT_CACHE_BYTES):
        if budget < 0:
            raise ValueError("the cache budget must be >= 0 bytes")
        self.budget = int(budget)
        self._entries: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self.nbytes = 0
        #: shards read from disk, and accesses served from memory, since creation
        self.loads = 0
        self.hits = 0
        self._last: tuple[int, dict[str, np.ndarray]] | None = None

    def get(self, key: int, load: Callable[[int], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
        last = self._last
        if last is not None and last[0] == key:  # consecutive accesses mostly hit one shard
            self.hits += 1
            return last[1]
        arrays = self._entries.get(key)
        if arrays is not None:
            self.hits += 1
            self._entries.move_to_end(key)
            self._last = (key, arrays)
            return arrays
        arrays = load(key)
        self.loads += 1
        self._entries[key] = arrays
        self.nbytes += sum(a.nbytes for a in arrays.values())
        while self.nbytes > self.budget and len(self._entries) > 1:
            _, old = self._entries.popitem(last=False)
            self.nbytes -= sum(a.nbytes for a in old.values())
        self._last = (key, arrays)
        return arrays

    def __len__(self) -> int:
        return len(self._entries)

    def clear(self) -> None:
        self._entries.clear()
        self._last = None
        self.nbytes = 0


def mapped_arrays(shard_path: Path, names: Iterable[str]) -> dict[str, np.ndarray] | None:
    """The arrays of a shard as read-only views of memory-mapped chunk files, or None when any
    of them is not stored as one uncompressed little-endian chunk (then read it through zarr).

    Mapping costs no reading: pages come from the OS page cache as the slices touch them, so a
    shard in the cache costs memory only for the meshes actually used.
    """
    out = {}
    for name in names:
        try:
            meta = json.loads((shard_path / name / "zarr.json").read_text(encoding="utf-8"))
            codecs = meta["codecs"]
            shape = tuple(meta["shape"])
            chunk = tuple(meta["chunk_grid"]["configuration"]["chunk_shape"])
            dtype = np.dtype(meta["data_type"]).newbyteorder("<")
            separator = meta["chunk_key_encoding"].get("configuration", {}).get("separator", "/")
        except (OSError, ValueError, KeyError, TypeError):
            return None
        plain = len(codecs) == 1 and codecs[0].get("name") == "bytes"
        little = codecs[0].get("configuration", {}).get("endian", "little") == "little" if plain else False
        if not (plain and little and chunk[:1] >= shape[:1] and meta["chunk_key_encoding"]["name"] == "default"):
            return None
        if 0 in shape:
            out[name] = np.zeros(shape, dtype)
            continue
        file = shard_path / name / separator.join(["c"] + ["0"] * len(shape))
        if not file.is_file():  # zarr leaves out a chunk equal to the fill value
            out[name] = np.full(shape, meta.get("fill_value", 0), dtype)
            continue
        if file.stat().st_size != int(np.prod(shape)) * dtype.itemsize:
            return None  # damaged: let zarr raise a clear error
        with open(file, "rb") as f:
            # MAP_POPULATE maps every page at once: far cheaper than one fault per page later
            flags = mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0)
            buffer = mmap.mmap(f.fileno(), 0, flags=flags, prot=mmap.PROT_READ)
        out[name] = np.frombuffer(buffer, dtype=dtype).reshape(shape)
    for array in out.values():
        array.flags.writeable = False  # shared with the page cache (and with every view)
    return out


def _as_set(value: str | Iterable[str] | None) -> set[str] | None:
    if value is None:
        return None
    return {value} if isinstance(value, str) else set(value)


class TokenizedDataset:
    """A tokenized dataset, or a filtered view of one.

    ``split``: "train", "test", "pretrain" (or several); ``category``: names or synset ids;
    ``variant``: "selected" (default: one mesh per model), "augmentation" or "all";
    ``cache_bytes``: the byte budget of the shard cache (shared by the views of :meth:`filter`;
    a copy sent to another process starts with an empty cache). A shard whose chunk files are
    missing or cut short raises :class:`~meshgpt_data.formats.spec.FormatError` when it is
    loaded; ``verify`` (default) also checks its arrays against their stored SHA-256 the first
    time it is loaded in a process, which finds bytes changed in place.

    >>> ds = TokenizedDataset("data/tokenized", split="train")    # doctest: +SKIP
    >>> mesh = ds[0]; mesh.vertices.shape, mesh.faces.shape         # doctest: +SKIP
    """

    def __init__(
        self,
        path: str | Path,
        split=None,
        category=None,
        variant: str = "selected",
        cache_bytes: int = DEFAULT_CACHE_BYTES,
        verify: bool = True,
    ):
        self.path = Path(path)
        self.cache = ShardCache(cache_bytes)
        #: Check each shard's checksums once, before its first use (chunk files are checked
        #: at every load either way: :mod:`meshgpt_data.formats.chunks`).
        self.verify = verify
        self._verified: set[int] = set()
        self.index = read_index(self.path, TOKENIZED_FORMAT_NAME)
        self.levels = int(self.index["config"]["levels"])
        #: The spoiled faces tokenize left out (``drop_faces``); augmented draws leave them out too.
        self.drop_faces: tuple[str, ...] = tuple(self.index["config"].get("drop_faces", ()))
        self._shards: list[Shard] = []
        ids, categories, splits, first, count, kinds, mesh_shard, mesh_local = [], [], [], [], [], [], [], []
        n_meshes = 0
        for s, entry in enumerate(self.index["shards"]):
            shard = Shard(self.path / entry["path"], TOKENIZED_FORMAT_NAME)
            self._shards.append(shard)
            offsets = shard.read("model_mesh_offsets")
            ids += shard.attrs["model_ids"]
            categories += shard.attrs["model_categories"]
            splits.append(shard.read("model_split"))
            first.append(offsets[:-1] + n_meshes)
            count.append(np.diff(offsets))
            kinds.append(shard.read("mesh_variant"))
            mesh_shard.append(np.full(offsets[-1], s, np.int32))
            mesh_local.append(np.arange(offsets[-1], dtype=np.int64))
            n_meshes += int(offsets[-1])

        def cat(parts, dtype):
            return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)

        self.model_ids: list[str] = ids
        self.model_categories: list[str] = categories
        self.model_split = cat(splits, np.uint8)
        self._model_first = cat(first, np.int64)
        self._model_count = cat(count, np.int64)
        self._mesh_variant = cat(kinds, np.uint8)
        self._mesh_shard = cat(mesh_shard, np.int32)
        self._mesh_local = cat(mesh_local, np.int64)
        self._mesh_model = np.repeat(np.arange(len(ids)), self._model_count)
        self._row = {model_id: i for i, model_id in enumerate(ids)}
        self._select = self._selection(split, category, variant)

    # -- filtering ----------------------------------------------------------------------------
    def _selection(self, split, category, variant) -> np.ndarray:
        words = [f"split={','.join(sorted(_as_set(split)))}" if split is not None else "",
                 f"category={','.join(sorted(_as_set(category)))}" if category is not None else "",
                 f"variant={variant}" if variant != "selected" else ""]
        self._view_text = " ".join(w for w in words if w) or "every model"
        if variant not in ("selected", "augmentation", "all"):
            raise ValueError("variant must be 'selected', 'augmentation' or 'all'")
        keep = np.ones(len(self._mesh_variant), bool)
        if variant != "all":
            keep &= self._mesh_variant == VARIANT_KINDS.index(variant)
        splits = _as_set(split)
        if splits is not None:
            unknown = splits - set(SPLITS)
            if unknown:
                raise ValueError(f"unknown split {sorted(unknown)}; splits are {SPLITS}")
            codes = [SPLITS.index(s) for s in splits]
            keep &= np.isin(self.model_split, codes)[self._mesh_model]
        cats = _as_set(category)
        if cats is not None:
            match = np.array(
                [c in cats or i.split("/", 1)[0] in cats for i, c in zip(self.model_ids, self.model_categories)],
                bool,
            )
            keep &= match[self._mesh_model] if len(match) else keep
        return np.flatnonzero(keep)

    def filter(self, split=None, category=None, variant: str = "selected") -> "TokenizedDataset":
        """A view with other filters, sharing this dataset's loaded shards."""
        view = object.__new__(TokenizedDataset)
        view.__dict__.update(self.__dict__)
        view.__dict__.pop("_view_models_cache", None)
        view._select = view._selection(split, category, variant)
        return view

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["cache"] = ShardCache(self.cache.budget)  # no arrays through pickle
        state["_verified"] = set()  # each process checks what it reads
        return state

    # -- access -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._select)

    def _read_shard(self, s: int) -> dict[str, np.ndarray]:
        shard = self._shards[s]
        names = [spec.name for spec in shard.specs]
        checksums = shard.attrs.get("checksums", {})
        check_chunks(shard.path, names, checksums)  # a missing chunk would read as zeros
        mapped = mapped_arrays(shard.path, names)
        arrays = mapped if mapped is not None else shard.read_arrays()
        if self.verify and s not in self._verified:
            check_checksums(shard.path, arrays, checksums)
            self._verified.add(s)
        return arrays

    def mesh(self, g: int) -> TokenizedMesh:
        """The mesh at global mesh index ``g`` (ignoring the filters)."""
        a = self.cache.get(int(self._mesh_shard[g]), self._read_shard)
        n = self._mesh_local[g]
        m = self._mesh_model[g]

        def rows(name: str, offsets: str) -> np.ndarray:
            o = a[offsets]
            return a[name][o[n] : o[n + 1]]

        return TokenizedMesh(
            id=self.model_ids[m],
            category=self.model_categories[m],
            split=SPLITS[self.model_split[m]],
            variant=VARIANT_KINDS[a["mesh_variant"][n]],
            angle=float(a["mesh_angle"][n]),
            hausdorff=float(a["mesh_hausdorff"][n]),
            vertices=rows("vertices", "mesh_vertex_offsets"),
            faces=rows("faces", "mesh_face_offsets"),
            adjacency=rows("adjacency", "mesh_adjacency_offsets"),
            float_vertices=rows("float_vertices", "mesh_float_vertex_offsets"),
            float_faces=rows("float_faces", "mesh_float_face_offsets"),
        )

    def __getitem__(self, key: int | str) -> TokenizedMesh:
        """By position in this view, or by model id (that model's selected variant)."""
        if isinstance(key, str):
            return self.mesh(int(self._model_first[self._model_row(key)]))
        if key < 0:
            key += len(self._select)
        return self.mesh(int(self._select[key]))

    def __iter__(self) -> Iterator[TokenizedMesh]:
        for g in self._select:
            yield self.mesh(int(g))

    def shard_nbytes(self) -> np.ndarray:
        """Bytes each shard's arrays take in memory, from the array metadata (nothing read)."""
        if not hasattr(self, "_shard_nbytes"):
            self._shard_nbytes = np.array(
                [sum(shard._group[spec.name].nbytes for spec in shard.specs) for shard in self._shards],
                np.int64,
            )
        return self._shard_nbytes

    def block_order(self, seed: int | tuple[int, ...] = 0, shards_at_once: int | None = None) -> np.ndarray:
        """A random permutation of the positions of this view that the shard cache can serve.

        Shards are shuffled and taken ``shards_at_once`` at a time; the items of those shards are
        shuffled together and come before the next group's. Default: as many shards as fit in
        half the cache budget (at least one), so each shard is read once per pass. Same ``seed``,
        same order. Hand it to a DataLoader as its ``sampler`` (one seed per epoch).
        """
        rng = np.random.default_rng(seed)
        shard_of = self._mesh_shard[self._select]
        n_shards = len(self._shards)
        if shards_at_once is None:
            sizes = self.shard_nbytes()
            typical = int(np.median(sizes)) if len(sizes) else 1
            shards_at_once = max(1, self.cache.budget // 2 // max(typical, 1))
        if shards_at_once < 1:
            raise ValueError("shards_at_once must be at least 1")
        shard_rank = np.empty(n_shards, np.int64)
        shard_rank[rng.permutation(n_shards)] = np.arange(n_shards)
        group = shard_rank[shard_of] // shards_at_once
        # sort by group, random within a group
        return np.lexsort((rng.random(len(shard_of)), group)).astype(np.int64)

    def _view_models(self) -> np.ndarray:
        """(models,) bool: the models this view selects a mesh of."""
        cached = self.__dict__.get("_view_models_cache")
        if cached is None or cached[0] is not self._select:
            mask = np.zeros(len(self.model_ids), bool)
            mask[self._mesh_model[self._select]] = True
            cached = (self._select, mask)
            self.__dict__["_view_models_cache"] = cached
        return cached[1]

    def _model_row(self, model_id: str) -> int:
        """The row of a model of this view; KeyError naming the view when it is not in it."""
        m = self._row.get(model_id)
        if m is None:
            raise KeyError(f"no model {model_id!r} in {self.path}")
        if not self._view_models()[m]:
            raise KeyError(f"model {model_id!r} is in {self.path} but not in this view "
                           f"({self.describe_view()}): it is in the {SPLITS[self.model_split[m]]} split")
        return m

    def describe_view(self) -> str:
        """The filters of this view in words (``split=train``, ...)."""
        return getattr(self, "_view_text", "every model")

    def __contains__(self, model_id: str) -> bool:
        """Whether the model is in this view (its split and categories)."""
        m = self._row.get(model_id)
        return m is not None and bool(self._view_models()[m])

    def variants(self, key: int | str) -> list[TokenizedMesh]:
        """Every stored mesh of a model (by id, or of the item at a position), selected first."""
        m = self._model_row(key) if isinstance(key, str) else int(self._mesh_model[self._select[key]])
        first = int(self._model_first[m])
        return [self.mesh(g) for g in range(first, first + int(self._model_count[m]))]

    def model_mesh_range(self, i: int) -> tuple[int, int]:
        """Global mesh indices ``[start, stop)`` of the model of item ``i`` (for random variants)."""
        m = int(self._mesh_model[self._select[i]])
        first = int(self._model_first[m])
        return first, first + int(self._model_count[m])

    def shard_model_ids(self, s: int) -> list[str]:
        """Ids of the models of shard ``s``, in order."""
        return list(self._shards[s].attrs["model_ids"])

    @property
    def rejections(self) -> list[dict[str, str]]:
        return [r for shard in self._shards for r in shard.attrs["rejections"]]
