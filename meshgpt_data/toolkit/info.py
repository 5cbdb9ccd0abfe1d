"""``meshgpt-data info`` over any dataset this project writes; the table the stats plot reads too.

Both formats (decimated and tokenized) are read through :func:`mesh_table`, one row per model's
selected mesh, built from whole arrays (no per-mesh zarr calls).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..formats import spec as fmt
from ..formats.decimated import Shard


def dataset_format(path: str | Path) -> str:
    return fmt.read_index(Path(path))["format"]


MESH_FORMATS = (fmt.FORMAT_NAME, fmt.TOKENIZED_FORMAT_NAME)


def _shards(path: Path, index: dict) -> list[Shard]:
    if index["format"] not in MESH_FORMATS:
        raise fmt.FormatError(
            f"{path} is a {index['format']} dataset; this tool reads {' and '.join(MESH_FORMATS)}"
        )
    return [Shard(path / entry["path"], index["format"]) for entry in index["shards"]]


def mesh_table(path: str | Path) -> dict[str, np.ndarray]:
    """Per kept model, its selected mesh: ``id``, ``category`` (str arrays), ``faces``,
    ``vertices``, ``source_faces`` (int), ``angle``, ``hausdorff`` (float), and for tokenized
    datasets ``split`` (str); plus ``all_faces``, the face count of every stored mesh. A shard
    with a missing, cut-short or changed chunk raises
    :class:`~meshgpt_data.formats.spec.FormatError`."""
    path = Path(path)
    index = fmt.read_index(path)
    tokenized = index["format"] == fmt.TOKENIZED_FORMAT_NAME
    prefix, per_model = ("mesh", "model_mesh_offsets") if tokenized else ("variant", "model_variant_offsets")
    cols: dict[str, list] = {k: [] for k in ("id", "category", "faces", "vertices", "source_faces", "angle", "hausdorff", "split", "all_faces")}
    for shard in _shards(path, index):
        a = shard.load(verify=True)  # checked against the stored checksums: nothing damaged is counted
        first = a[per_model][:-1]
        vo = a[f"{prefix}_vertex_offsets"]
        fo = a[f"{prefix}_face_offsets"]
        cols["id"] += shard.attrs["model_ids"]
        cols["category"] += shard.attrs["model_categories"]
        cols["faces"].append(fo[first + 1] - fo[first])
        cols["vertices"].append(vo[first + 1] - vo[first])
        cols["source_faces"].append(a["model_source_faces"])
        cols["angle"].append(a[f"{prefix}_angle"][first])
        cols["hausdorff"].append(a[f"{prefix}_hausdorff"][first])
        cols["all_faces"].append(np.diff(fo))
        if tokenized:
            cols["split"] += [fmt.SPLITS[c] for c in a["model_split"]]
    out = {}
    for k, v in cols.items():
        if k in ("id", "category", "split"):
            out[k] = np.array(v, dtype=str)
        else:
            out[k] = np.concatenate(v) if v else np.zeros(0)
    if not tokenized:
        del out["split"]
    return out


def rejections(path: str | Path) -> list[dict]:
    path = Path(path)
    index = fmt.read_index(path)
    return [r for shard in _shards(path, index) for r in shard.attrs["rejections"]]


QUANTILES = (0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0)


def info(path: str | Path) -> dict:
    """Counts, splits, categories, face-count quantiles and provenance of a dataset."""
    path = Path(path)
    index = fmt.read_index(path)
    table = mesh_table(path)
    rejected = rejections(path)
    reasons: dict[str, int] = {}
    for r in rejected:
        reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
    categories, counts = np.unique(table["category"], return_counts=True)
    faces = table["faces"]
    report = {
        "path": str(path),
        "format": index["format"],
        "version": index["version"],
        "complete": index.get("complete", False),
        "shards": len(index["shards"]),
        "models": int(len(table["id"])),
        "meshes": int(len(table["all_faces"])),
        "rejected": len(rejected),
        "rejection_counts": dict(sorted(reasons.items())),
        "categories": {str(c): int(n) for c, n in zip(categories, counts)},
        "selected_faces_quantiles": (
            {f"{q:g}": float(np.quantile(faces, q)) for q in QUANTILES} if len(faces) else {}
        ),
        "config": index.get("config", {}),
    }
    report["staged"] = staged_counts(path)
    if "split" in table:
        names, n = np.unique(table["split"], return_counts=True)
        report["splits"] = {s: int(dict(zip(names, n)).get(s, 0)) for s in fmt.SPLITS}
    decimate_index = index.get("decimate", index)
    report["provenance"] = {
        "source_root": decimate_index.get("source_root"),
        "versions": decimate_index.get("provenance", {}).get("versions", {}),
        "worker_versions": decimate_index.get("provenance", {}).get("worker_versions", {}),
        "decimate_config": decimate_index.get("config", {}) if "decimate" in index else None,
    }
    return report


def staged_counts(path: str | Path) -> dict:
    """What a stopped decimate run finished but did not yet write into a shard (its staging
    folder): ``models``, ``kept``, ``rejected`` and ``unreadable`` (damaged staged files, which
    the next run processes again). All zero for a complete dataset."""
    from ..formats.writer import load_staged

    staging = Path(path) / fmt.STAGING_DIR
    counts = {"models": 0, "kept": 0, "rejected": 0, "unreadable": 0}
    for item in sorted(staging.glob("*.npz")) if staging.is_dir() else []:
        counts["models"] += 1
        try:
            counts["kept" if load_staged(item, arrays=False).kept else "rejected"] += 1
        except Exception:  # a torn file from a killed run: the next run redoes that model
            counts["unreadable"] += 1
    return counts
