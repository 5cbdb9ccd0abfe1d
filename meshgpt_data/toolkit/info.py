"""Tools that take any dataset this project writes: info, stats (with plots), verify.

Both formats (decimated and tokenized) are read through :func:`mesh_table`, one row per model's
selected mesh, built from whole arrays (no per-mesh zarr calls).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zarr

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
    datasets ``split`` (str); plus ``all_faces``, the face count of every stored mesh."""
    path = Path(path)
    index = fmt.read_index(path)
    tokenized = index["format"] == fmt.TOKENIZED_FORMAT_NAME
    prefix, per_model = ("mesh", "model_mesh_offsets") if tokenized else ("variant", "model_variant_offsets")
    cols: dict[str, list] = {k: [] for k in ("id", "category", "faces", "vertices", "source_faces", "angle", "hausdorff", "split", "all_faces")}
    for shard in _shards(path, index):
        a = shard.arrays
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


def plot_stats(path: str | Path, out_png: str | Path) -> Path:
    """Histograms per category: faces and vertices per mesh, chosen angle, Hausdorff distance,
    and source faces against selected faces (log-log scatter). Writes a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = mesh_table(path)
    cats = sorted(set(t["category"].tolist()))
    fig, axes = plt.subplots(2, 3, figsize=(15, 8.5))
    panels = [
        ("faces", "faces per mesh (selected variant)", axes[0, 0]),
        ("vertices", "vertices per mesh (selected variant)", axes[0, 1]),
        ("angle", "chosen dissolve angle (degrees; 0 = original)", axes[0, 2]),
        ("hausdorff", "Hausdorff distance of the selection", axes[1, 0]),
    ]
    for key, title, ax in panels:
        values = t[key]
        bins = np.histogram_bin_edges(values, bins=30) if len(values) else 10
        for c in cats:
            ax.hist(values[t["category"] == c], bins=bins, alpha=0.55, label=c)
        ax.set_title(title)
        ax.set_ylabel("models")
    ax = axes[1, 1]
    for c in cats:
        m = t["category"] == c
        ax.scatter(t["source_faces"][m], t["faces"][m], s=12, alpha=0.7, label=c)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("faces before decimation (source)")
    ax.set_ylabel("faces after (selected)")
    ax.set_title("faces before vs after decimation")
    ax = axes[1, 2]
    ax.hist(t["all_faces"], bins=30, color="gray")
    ax.set_title("faces per stored mesh (all variants)")
    for ax in axes.flat[:5]:
        if cats:
            ax.legend(fontsize=8)
    fig.suptitle(f"{Path(path).name}: {len(t['id'])} models")
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=80)
    plt.close(fig)
    return out_png


# -- verify ------------------------------------------------------------------------------------


@dataclass
class VerifyReport:
    path: str
    format: str = ""
    shards: int = 0
    models: int = 0
    meshes: int = 0
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict:
        return {"ok": self.ok, "path": self.path, "format": self.format, "shards": self.shards,
                "models": self.models, "meshes": self.meshes, "problems": self.problems}


def _check_offsets(name: str, o: np.ndarray, total: int, problems: list[str], where: str) -> bool:
    if len(o) == 0 or o[0] != 0 or o[-1] != total or (np.diff(o) < 0).any():
        problems.append(f"{where}: {name} is not a valid offsets array for {total} rows")
        return False
    return True


def verify(path: str | Path, deep: bool = True) -> VerifyReport:
    """Re-check every stored checksum and invariant; each problem names its shard.

    ``deep``: also re-run the per-mesh checks (canonical order, adjacency, face ranges, delta).
    """
    from ..mesh.quantize import face_adjacency, order_mesh

    path = Path(path)
    report = VerifyReport(str(path))
    try:
        index = fmt.read_index(path)
    except fmt.FormatError as e:
        report.problems.append(str(e))
        return report
    report.format = index["format"]
    if report.format not in MESH_FORMATS:
        report.problems.append(f"{path}: verify reads {' and '.join(MESH_FORMATS)}, not {report.format}")
        return report
    tokenized = report.format == fmt.TOKENIZED_FORMAT_NAME
    specs = fmt.TOKENIZED_ARRAYS if tokenized else fmt.SHARD_ARRAYS
    config = index.get("config", {})
    problems = report.problems
    if not index.get("complete"):
        problems.append("index: the run that wrote this dataset did not complete (rerun it)")
    listed = {entry["path"] for entry in index["shards"]}
    for extra in sorted((path / fmt.SHARDS_DIR).glob("shard-*.zarr")):
        if f"{fmt.SHARDS_DIR}/{extra.name}" not in listed:
            problems.append(f"{extra.name}: on disk but not in the index (left by an interrupted run)")
    for entry in index["shards"]:
        where = entry["name"]
        report.shards += 1
        try:
            group = zarr.open_group(str(path / entry["path"]), mode="r", zarr_format=3)
            attrs = dict(group.attrs)
            fmt.check_version(attrs, where, report.format)
        except Exception as e:
            problems.append(f"{where}: cannot open the shard ({type(e).__name__}: {e})")
            continue
        a = {}
        for spec in specs:
            try:
                a[spec.name] = group[spec.name][...]
            except Exception as e:
                problems.append(f"{where}: array {spec.name} unreadable, the shard is truncated or corrupted ({type(e).__name__}: {e})")
                continue
            if fmt.array_checksum(a[spec.name]) != attrs.get("checksums", {}).get(spec.name):
                problems.append(f"{where}: array {spec.name} does not match its stored checksum")
            dtype = spec.dtype if spec.name != "vertices" or not tokenized or int(attrs.get("levels", 128)) <= 256 else "uint16"
            if str(a[spec.name].dtype) != dtype:
                problems.append(f"{where}: array {spec.name} has dtype {a[spec.name].dtype}, expected {dtype}")
        if len(a) < len(specs):
            continue
        ids = attrs["model_ids"]
        report.models += len(ids)
        try:  # attributes have no checksum: ids and categories are checked by their rules
            fmt.check_model_names(ids, attrs.get("model_categories", []), where)
        except fmt.FormatError as e:
            problems.append(str(e))
        count_key = "models" if tokenized else "kept"
        if entry.get(count_key) != len(ids):
            problems.append(f"{where}: the index lists {entry.get(count_key)} models, the shard holds {len(ids)}")
        prefix, per_model = ("mesh", "model_mesh_offsets") if tokenized else ("variant", "model_variant_offsets")
        n = len(a[f"{prefix}_angle"])
        report.meshes += n
        ok = _check_offsets(per_model, a[per_model], n, problems, where) and len(a[per_model]) == len(ids) + 1
        ok &= _check_offsets(f"{prefix}_vertex_offsets", a[f"{prefix}_vertex_offsets"], len(a["vertices"]), problems, where)
        ok &= _check_offsets(f"{prefix}_face_offsets", a[f"{prefix}_face_offsets"], len(a["faces"]), problems, where)
        if tokenized:
            ok &= _check_offsets("mesh_adjacency_offsets", a["mesh_adjacency_offsets"], len(a["adjacency"]), problems, where)
            ok &= _check_offsets("mesh_float_vertex_offsets", a["mesh_float_vertex_offsets"], len(a["float_vertices"]), problems, where)
            ok &= _check_offsets("mesh_float_face_offsets", a["mesh_float_face_offsets"], len(a["float_faces"]), problems, where)
        if not ok:
            continue
        max_faces = config.get("max_faces", 800)
        face_counts = np.diff(a[f"{prefix}_face_offsets"])
        if (face_counts > max_faces).any() or (face_counts == 0).any():
            problems.append(f"{where}: a mesh has 0 or more than {max_faces} faces")
        if tokenized:
            _verify_tokenized(where, a, attrs, index, problems, deep, order_mesh, face_adjacency)
        else:
            _verify_decimated(where, a, config, problems, deep)
    return report


def _mesh_slices(a: dict, prefix: str, n: int):
    vo, fo = a[f"{prefix}_vertex_offsets"], a[f"{prefix}_face_offsets"]
    return a["vertices"][vo[n] : vo[n + 1]], a["faces"][fo[n] : fo[n + 1]]


def _verify_decimated(where: str, a: dict, config: dict, problems: list[str], deep: bool) -> None:
    delta = config.get("delta", 0.01)
    v = a["vertices"]
    if not np.isfinite(v).all() or (np.abs(v) > 0.5 + 1e-5).any():
        problems.append(f"{where}: vertices outside the canonical unit box or not finite")
    if (a["variant_hausdorff"] >= delta).any() or (a["variant_hausdorff"] < 0).any():
        problems.append(f"{where}: a stored variant has a Hausdorff distance outside [0, delta)")
    if deep:
        for n in range(len(a["variant_angle"])):
            verts, faces = _mesh_slices(a, "variant", n)
            if len(faces) and (faces.min() < 0 or faces.max() >= len(verts)):
                problems.append(f"{where}: variant {n} has face indices out of range")


def _verify_tokenized(where, a, attrs, index, problems, deep, order_mesh, face_adjacency) -> None:
    from ..tokenize.stage import TokenizeConfig, split_of

    levels = int(attrs.get("levels", 128))
    if len(a["vertices"]) and int(a["vertices"].max()) >= levels:
        problems.append(f"{where}: a vertex coordinate is >= levels ({levels})")
    kinds = a["mesh_variant"]
    firsts = a["model_mesh_offsets"][:-1]
    if (kinds[firsts] != 0).any() or (np.delete(kinds, firsts) != 1).any():
        problems.append(f"{where}: each model must start with its selected mesh, then augmentation meshes")
    config = TokenizeConfig(**{k: v for k, v in index["config"].items()})
    expected = [fmt.SPLITS.index(split_of(i, c, config)) for i, c in zip(attrs["model_ids"], attrs["model_categories"])]
    if list(a["model_split"]) != expected:
        problems.append(f"{where}: model_split disagrees with the split rule and seed")
    if not deep:
        return
    ao = a["mesh_adjacency_offsets"]
    for n in range(len(kinds)):
        verts, faces = _mesh_slices(a, "mesh", n)
        if len(faces) and (faces.min() < 0 or faces.max() >= len(verts)):
            problems.append(f"{where}: mesh {n} has face indices out of range")
            continue
        ov, of = order_mesh(verts, faces)
        if not (np.array_equal(ov, verts) and np.array_equal(of, faces)):
            problems.append(f"{where}: mesh {n} is not in canonical order")
        if not np.array_equal(face_adjacency(faces), a["adjacency"][ao[n] : ao[n + 1]]):
            problems.append(f"{where}: mesh {n} has a wrong face adjacency")


# -- preview -----------------------------------------------------------------------------------


def preview(
    path: str | Path,
    out_png: str | Path,
    ids: list[str] | None = None,
    count: int = 6,
    cell_size: int = 256,
) -> Path:
    """A grid image: per model, the cleaned original beside the selected decimation beside its
    quantized form, rendered by Blender with edges drawn (see :mod:`meshgpt_data.blender.preview`).

    Works on decimated and tokenized datasets; the original is read again from the source tree
    recorded in the index (its cell stays empty, labelled, if the file is gone).
    """
    from ..blender.preview import render_grid
    from ..formats.decimated import DecimatedDataset
    from ..mesh.quantize import dequantize, quantize_mesh
    from ..mesh.reading import load_clean_mesh

    path = Path(path)
    index = fmt.read_index(path)
    if index["format"] == fmt.TOKENIZED_FORMAT_NAME:
        decimated_path = Path(index["source"])
        levels = int(index["config"]["levels"])
    else:
        decimated_path, levels = path, 128
    decimated = DecimatedDataset(decimated_path)
    source_root = Path(decimated.index["source_root"])
    up_axis = decimated.index["config"].get("up_axis", "y")
    chosen = ids or decimated.ids[:count]
    rows = []
    for model_id in chosen:
        model = decimated[model_id]  # KeyError names an unknown id
        try:
            v, f, _ = load_clean_mesh(source_root / model.source, up_axis=up_axis)
            original = (v, f, f"{model.id.split('/')[-1][:10]}: original {len(f)} faces")
        except Exception:
            original = None
        sel = model.selected
        q, qf = quantize_mesh(sel.vertices, sel.faces, levels)
        rows.append(
            [
                original,
                (sel.vertices, sel.faces, f"decimated {sel.angle:g}° {len(sel.faces)} faces"),
                (dequantize(q, levels), qf, f"{levels} levels {len(qf)} faces"),
            ]
        )
    render_grid(rows, out_png, cell_size=cell_size, titles=["original", "decimated", "quantized"])
    return Path(out_png)
