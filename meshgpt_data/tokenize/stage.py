"""The tokenize stage: decimated meshes -> ordered, discretized training shards with splits.

Every kept model's selected variant and augmentation variants go through the one canonical
:func:`meshgpt_data.mesh.quantize.quantize_mesh` (7-bit by default) and
:func:`meshgpt_data.mesh.quantize.face_adjacency`. Tokenized shard k holds the models of decimated shard
k, in the same order, so the output is deterministic and a rerun resumes shard by shard; each
shard is written once, by this process, atomically.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..formats import spec as fmt
from ..formats.decimated import Shard
from ..formats.writer import DatasetDir, OutputError, write_group
from ..mesh.quantize import DEFAULT_LEVELS, FACE_DEFECTS, face_adjacency, quantization_defects, quantize_mesh

#: The paper's fine-tuning categories: chair, table, bench, lamp.
FINETUNE_SYNSETS: tuple[str, ...] = ("03001627", "04379243", "02828884", "03636649")


class TokenizeError(OutputError):
    pass


#: How tokenized shards may be stored: uncompressed (memory-mapped by the reader, no decoding),
#: Blosc LZ4 with byte shuffle (as small as zstd here, ~3x faster to decode), or zstd.
COMPRESSIONS: tuple[str, ...] = ("none", "lz4", "zstd")


def tokenized_compressors(compression: str = "none"):
    """zarr ``compressors`` for a tokenized shard (see :data:`COMPRESSIONS`)."""
    from zarr.codecs import BloscCodec, ZstdCodec

    if compression == "none":
        return None
    if compression == "lz4":
        return [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")]
    if compression == "zstd":
        return [ZstdCodec(level=0)]
    raise ValueError(f"compression must be one of {', '.join(COMPRESSIONS)}")


@dataclass(frozen=True)
class TokenizeConfig:
    """Everything that decides what the tokenize stage writes."""

    #: Discretization levels per axis (128 = the paper's 7 bits).
    levels: int = DEFAULT_LEVELS
    #: A mesh with more faces after discretization is not stored (its model is rejected if it is
    #: the selected variant).
    max_faces: int = fmt.MAX_FACES
    #: Fraction of each fine-tuning category in the test split (paper: 9:1).
    test_fraction: float = 0.1
    #: Seed of the split hash.
    split_seed: int = 0
    #: Categories split train/test (synset ids or category names); all others are "pretrain".
    finetune_categories: tuple[str, ...] = FINETUNE_SYNSETS
    #: Storage of the shards (:data:`COMPRESSIONS`): "none" is about 3x the disk of "lz4" and the
    #: fastest to read (memory-mapped).
    compression: str = "none"
    #: Faces to leave out of the discretized meshes, from ``FACE_DEFECTS``: "zero_area" (three
    #: distinct vertices on one grid line) and "flipped" (the discretized normal points against
    #: the float face's). Default: none, every face with three distinct vertices is kept.
    drop_faces: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "levels", int(self.levels))
        object.__setattr__(self, "max_faces", int(self.max_faces))
        object.__setattr__(self, "test_fraction", float(self.test_fraction))
        object.__setattr__(self, "split_seed", int(self.split_seed))
        object.__setattr__(self, "finetune_categories", tuple(self.finetune_categories))
        object.__setattr__(self, "drop_faces", tuple(sorted(set(self.drop_faces))))
        unknown = set(self.drop_faces) - set(FACE_DEFECTS)
        if unknown:
            raise ValueError(
                f"drop_faces: unknown {', '.join(sorted(unknown))}; choose from {', '.join(FACE_DEFECTS)}"
            )
        if not 2 <= self.levels <= 1 << 16:
            raise ValueError("levels must be between 2 and 65536")
        if not 0.0 <= self.test_fraction <= 1.0:
            raise ValueError("test_fraction must lie in [0, 1]")
        if self.max_faces < 1:
            raise ValueError("max_faces must be at least 1")
        if self.compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {', '.join(COMPRESSIONS)}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["finetune_categories"] = list(self.finetune_categories)
        d["drop_faces"] = list(self.drop_faces)
        return d


def split_of(model_id: str, category: str, config: TokenizeConfig) -> str:
    """``"train"``, ``"test"`` or ``"pretrain"`` for a model, from a hash of its id.

    A model of a fine-tuning category (its synset, the part of the id before ``/``, or its
    category name is listed) is in ``test`` when ``sha256(f"{split_seed}:{model_id}")``, read as
    a number in [0, 1), is below ``test_fraction``; adding models never moves existing ones.
    """
    wanted = {c.lower() for c in config.finetune_categories}
    synset = model_id.split("/", 1)[0]
    if synset.lower() not in wanted and category.lower() not in wanted:
        return "pretrain"
    digest = hashlib.sha256(f"{config.split_seed}:{model_id}".encode()).digest()
    u = int.from_bytes(digest[:8], "big") / 2.0**64
    return "test" if u < config.test_fraction else "train"


@dataclass
class TokenizeSummary:
    out: str
    models: int
    meshes: int
    rejected: int
    dropped_variants: int
    resumed_shards: int
    splits: dict[str, int]
    seconds: float
    rejections: list[dict[str, str]] = field(default_factory=list)
    #: over the stored meshes: faces with three distinct discretized vertices, of those the
    #: zero-area and flipped ones, and the faces removed by drop_faces
    faces: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self) | {"seconds": round(self.seconds, 3)}


def tokenize_shard(shard: Shard, config: TokenizeConfig) -> tuple[dict[str, np.ndarray], dict, dict]:
    """Arrays, attributes and quantization face counts of the tokenized version of one
    decimated shard.

    The counts, over the stored meshes: ``faces_distinct`` (faces whose three discretized
    vertices differ), of those ``faces_zero_area`` and ``faces_flipped``
    (:func:`~meshgpt_data.mesh.quantize.quantization_defects`), and ``faces_dropped`` (removed by
    ``drop_faces``).

    The shard's arrays are checked against their stored checksums first: a damaged source shard
    raises :class:`meshgpt_data.formats.spec.FormatError` naming it, rather than being tokenized.
    """
    shard.load(verify=True)
    model_rows, mesh_rows = [], []
    rejections, dropped = [], []
    defect_counts = dict.fromkeys(("faces_distinct", "faces_zero_area", "faces_flipped", "faces_dropped"), 0)
    for m in range(len(shard.ids)):
        model = shard.model(m)
        meshes = []
        for v in model.variants:
            defects = quantization_defects(v.vertices, v.faces, config.levels)
            q, f = quantize_mesh(v.vertices, v.faces, config.levels, config.drop_faces, defects)
            reason = ""
            if len(f) == 0:
                reason = "empty"
            elif len(f) > config.max_faces:
                reason = "too_many_faces"
            if reason and v.selected:
                detail = (
                    f"every face collapsed when discretized to {config.levels} levels"
                    if reason == "empty"
                    else f"{len(f)} faces after discretization > {config.max_faces}"
                )
                rejections.append(
                    {"id": model.id, "category": model.category, "reason": reason, "detail": detail}
                )
                break
            if reason:
                dropped.append({"id": model.id, "angle": v.angle, "reason": reason})
                continue
            meshes.append((0 if v.selected else 1, v, q, f, face_adjacency(f)))
            defect_counts["faces_distinct"] += int(defects["distinct"].sum())
            defect_counts["faces_zero_area"] += int(defects["zero_area"].sum())
            defect_counts["faces_flipped"] += int(defects["flipped"].sum())
            defect_counts["faces_dropped"] += int(sum(defects[d].sum() for d in config.drop_faces))
        else:
            model_rows.append((model, split_of(model.id, model.category, config)))
            mesh_rows.append(meshes)
    flat = [mesh for meshes in mesh_rows for mesh in meshes]

    def offsets(counts) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(list(counts), dtype=np.int64)]).astype(np.int64)

    def cat(parts, dtype, width) -> np.ndarray:
        return np.concatenate(parts).astype(dtype) if parts else np.zeros((0, width), dtype)

    coord = np.uint8 if config.levels <= 256 else np.uint16
    arrays = {
        "model_split": np.array([fmt.SPLITS.index(s) for _, s in model_rows], np.uint8),
        "model_source_faces": np.array([m.source_faces for m, _ in model_rows], np.int32),
        "model_mesh_offsets": offsets(len(meshes) for meshes in mesh_rows),
        "mesh_variant": np.array([kind for kind, *_ in flat], np.uint8),
        "mesh_angle": np.array([v.angle for _, v, *_ in flat], np.float32),
        "mesh_hausdorff": np.array([v.hausdorff for _, v, *_ in flat], np.float64),
        "mesh_vertex_offsets": offsets(len(q) for _, _, q, _, _ in flat),
        "mesh_face_offsets": offsets(len(f) for _, _, _, f, _ in flat),
        "mesh_adjacency_offsets": offsets(len(e) for *_, e in flat),
        "mesh_float_vertex_offsets": offsets(len(v.vertices) for _, v, *_ in flat),
        "mesh_float_face_offsets": offsets(len(v.faces) for _, v, *_ in flat),
        "vertices": cat([q for _, _, q, _, _ in flat], coord, 3),
        "faces": cat([f for _, _, _, f, _ in flat], np.int32, 3),
        "adjacency": cat([e for *_, e in flat], np.int32, 2),
        "float_vertices": cat([v.vertices for _, v, *_ in flat], np.float32, 3),
        "float_faces": cat([v.faces for _, v, *_ in flat], np.int32, 3),
    }
    attrs = {
        "format": fmt.TOKENIZED_FORMAT_NAME,
        "version": fmt.TOKENIZED_FORMAT_VERSION,
        "shard": shard.attrs["shard"],
        "levels": config.levels,
        "model_ids": [model.id for model, _ in model_rows],
        "model_categories": [model.category for model, _ in model_rows],
        "rejections": rejections,
        "dropped_variants": dropped,
    }
    return arrays, attrs, defect_counts


def _plan_digest(decimate_index: dict, config: TokenizeConfig) -> str:
    h = hashlib.sha256(json.dumps(config.to_dict(), sort_keys=True).encode())
    h.update(json.dumps(decimate_index.get("shards", []), sort_keys=True).encode())
    h.update(str(decimate_index.get("plan_digest")).encode())
    return h.hexdigest()


def tokenize_dataset(
    source: str | os.PathLike,
    out: str | os.PathLike,
    config: TokenizeConfig = TokenizeConfig(),
    overwrite: bool = False,
    progress=None,
) -> TokenizeSummary:
    """Tokenize a decimated dataset (``source``) into ``out``; resumes a partial ``out``.

    ``progress``, if given, has ``start(total, done)`` and ``advance(n)`` (models).
    """
    t0 = time.perf_counter()
    source, out = Path(source), Path(out)
    decimate_index = fmt.read_index(source, fmt.FORMAT_NAME)
    if not decimate_index.get("complete"):
        raise TokenizeError(
            f"{source} is an incomplete decimate run; finish it (rerun decimate) first"
        )
    fresh = {
        "format": fmt.TOKENIZED_FORMAT_NAME,
        "version": fmt.TOKENIZED_FORMAT_VERSION,
        "stage": "tokenize",
        "source": str(source.resolve()),
        "config": config.to_dict(),
        "plan_digest": _plan_digest(decimate_index, config),
        "splits_rule": "fine-tuning categories: test if sha256('<split_seed>:<id>') as a number "
        "in [0,1) < test_fraction, else train; other categories: pretrain",
        "decimate": decimate_index,
    }
    try:
        directory = DatasetDir(out, fresh, overwrite)
    except OutputError as e:
        raise TokenizeError(str(e)) from None
    try:
        written = directory.written()
        todo = [s for s in decimate_index["shards"] if s["name"] not in written]
        if progress:
            total = sum(s["kept"] for s in decimate_index["shards"])
            progress.start(total, total - sum(s["kept"] for s in todo))
        for entry in todo:
            try:
                shard = Shard(source / entry["path"])
                arrays, attrs, defect_counts = tokenize_shard(shard, config)
            except fmt.FormatError as e:
                raise TokenizeError(
                    f"{e}; stopped before tokenizing it (delete that shard directory and re-run "
                    "the same decimate command to rebuild it)"
                ) from None
            path = out / fmt.SHARDS_DIR / f"{entry['name']}.zarr"
            write_group(path, arrays, attrs, tokenized_compressors(config.compression))
            splits = np.bincount(arrays["model_split"], minlength=len(fmt.SPLITS))
            directory.add_shard(
                {
                    "name": entry["name"],
                    "path": f"{fmt.SHARDS_DIR}/{path.name}",
                    "models": len(attrs["model_ids"]),
                    "meshes": int(len(arrays["mesh_variant"])),
                    "rejected": len(attrs["rejections"]),
                    "dropped_variants": len(attrs["dropped_variants"]),
                    "faces": int(len(arrays["faces"])),
                    **defect_counts,
                    **{f"split_{name}": int(n) for name, n in zip(fmt.SPLITS, splits)},
                }
            )
            if progress:
                progress.advance(len(shard.ids))
        keys = ("models", "meshes", "rejected", "dropped_variants", "faces", "faces_distinct",
                "faces_zero_area", "faces_flipped", "faces_dropped")
        directory.finish(len(decimate_index["shards"]), keys + tuple(f"split_{s}" for s in fmt.SPLITS))
        index = directory.index
    finally:
        directory.close()
    rejections = []
    for entry in index["shards"]:
        rejections.extend(Shard(out / entry["path"], fmt.TOKENIZED_FORMAT_NAME).attrs["rejections"])
    totals = index["totals"]
    return TokenizeSummary(
        out=str(out),
        models=totals["models"],
        meshes=totals["meshes"],
        rejected=totals["rejected"],
        dropped_variants=totals["dropped_variants"],
        resumed_shards=len(written),
        splits={s: totals[f"split_{s}"] for s in fmt.SPLITS},
        seconds=time.perf_counter() - t0,
        rejections=rejections,
        faces={k: totals.get(k, 0) for k in ("faces", "faces_distinct", "faces_zero_area", "faces_flipped", "faces_dropped")},
    )
