"""``meshgpt-data verify``: re-check every stored checksum and invariant of a dataset."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zarr

from ..formats import spec as fmt
from ..formats.chunks import chunk_problems
from .info import MESH_FORMATS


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
        faults = chunk_problems(path / entry["path"], [spec.name for spec in specs], attrs.get("checksums", {}))
        if faults:  # one line per missing or cut-short chunk; the arrays would read as fill values
            problems.extend(f"{where}: {fault}" for fault in faults)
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
        max_faces = config.get("max_faces", fmt.MAX_FACES)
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
