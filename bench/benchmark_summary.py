"""What the micro and mini benchmarks share: reading a finished (or partial) pipeline directory
into one summary, the copy and held-out-split statistics, the negative control's soups, the
grid of samples beside their nearest training shapes, and the table.

Definitions (the same for every method and control of a run):

* valid, the structure figures, and COV / MMD / 1-NNA over valid samples and over all:
  ``meshgpt-model evaluate generation`` (``meshgpt_data.mesh.structure``), read from
  ``OUT/generation_<name>.json``.
* The training set's own nearest-neighbour distance: for up to ``QUERIES`` training shapes, the
  Chamfer distance to the nearest *other* training shape (shapes normalised per axis into
  [0,1]^3, 2048 points, as ``evaluate novelty``); its median is the copy threshold.
* A near-copy: a valid sample whose nearest training shape (``OUT/novelty_<name>/novelty.json``)
  is closer than that median. ``copy_share``: the share of valid samples that are near-copies
  (None when no sample is valid).
* ``test_near_train_share``: the share of test shapes whose nearest training shape is closer than
  that median. For a test split drawn like the training set (the tokenizer's hash split) this is
  about one half whatever the data (a test shape and a training shape are exchangeable: each is
  as likely as the other to lie nearer to the rest of the training set); far above one half would
  mean test shapes duplicate training shapes.
* Nearest neighbours are found in two stages (``nearest_references`` with ``CANDIDATES``
  candidates); ``nn_check`` compares them with the exhaustive search on a few queries.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
#: Training shapes used as queries for the copy threshold, and the two-stage search's candidates.
QUERIES, CANDIDATES = 300, 16
#: The paper's Table 3 (ShapeNet chairs), for reference; not measured here.
PAPER = {"codes": {"cov": 43.28, "mmd": 3.29, "one_nna": 75.51, "ae": 0.9849},
         "coordinates": {"cov": 27.50, "mmd": 4.51, "one_nna": 93.15}}


def run_pipeline(script: str, out: Path) -> None:
    """``--run``: run ``pipelines/SCRIPT OUT`` and print its last line (the summary's JSON)."""
    r = subprocess.run(["bash", str(ROOT / "pipelines" / script), str(out)], check=True, stdout=subprocess.PIPE,
                       text=True)
    print(r.stdout.strip().splitlines()[-1])


def summarise_and_print(summarise, out: Path, grid_rows: int, quiet: bool) -> None:
    """Write ``out``'s summary.json with ``summarise(out, grid_rows)``; print it unless ``quiet``."""
    sys.path.insert(0, str(ROOT))
    try:
        import bpy  # noqa: F401  (before anything that may load pymeshlab; the grid renders with it)
    except ImportError:
        pass
    summary = summarise(out, grid_rows)
    if not quiet:
        print(json.dumps(summary))


def write_outputs(out: Path, summary: dict, table_text: str, grid_rows: int) -> dict:
    """Write ``OUT/table.md``, ``OUT/grid.png`` (``grid_rows`` samples; 0: none; a failure is
    recorded in the summary, the figures matter more than the picture) and ``OUT/summary.json``."""
    (out / "table.md").write_text(table_text)
    try:
        path = grid(out, rows=grid_rows) if grid_rows else None
        summary["grid"] = str(path) if path else None
    except Exception as e:  # noqa: BLE001
        summary["grid"] = f"failed: {type(e).__name__}: {e}"
    (out / "summary.json").write_text(json.dumps(summary) + "\n")
    return summary


def read_json(path: Path):
    try:
        return json.loads(path.read_text()) if path.is_file() else None
    except json.JSONDecodeError:
        return None


def machine() -> dict:
    """The CPU this ran on (model, cores, the bf16 features), the load, and the commit."""
    flags, model = set(), platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and model in ("", "x86_64"):
                model = line.split(":", 1)[1].strip()
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    except OSError:
        pass
    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {"cpu": model, "cpus": os.cpu_count(), "avx512_bf16": "avx512_bf16" in flags, "amx_bf16": "amx_bf16" in flags,
            "load_average_1min_at_summary": os.getloadavg()[0], "commit": commit}


def stages(out: Path) -> dict:
    done = out / ".done"
    if not done.is_dir():
        return {}
    return {p.name: int(p.read_text() or 0) for p in sorted(done.glob("*")) if not p.name.startswith(".")}


# --------------------------------------------------------------------------- nearest neighbours


def point_sets(data: Path):
    """Per-axis point sets of a tokenized dataset's train and test splits (the novelty frame)."""
    from meshgpt_model.evaluate.shape_metrics import NUM_POINTS, build_point_set, dataset_items

    train = build_point_set(list(dataset_items(data, "train")), NUM_POINTS, "per-axis", 0, False, "train")
    try:
        test = build_point_set(list(dataset_items(data, "test")), NUM_POINTS, "per-axis", 0, False, "test")
    except ValueError:
        test = None
    return train, test


def split_statistics(data: Path, queries: int = QUERIES, candidates: int = CANDIDATES, check: int = 12) -> dict:
    """The copy threshold and the held-out split's closeness to the training set (see above)."""
    from meshgpt_model.evaluate.shape_metrics import nearest_references

    train, test = point_sets(data)
    rng = np.random.default_rng(0)
    if len(train) < 2:  # no nearest *other* training shape: no threshold, nothing to compare with
        return {"train": len(train), "threshold_queries": 0, "train_median_nearest_chamfer": None}
    q = np.sort(rng.choice(len(train), size=min(queries, len(train)), replace=False))
    d, idx = nearest_references(train.points[q], train.points, k=2, candidates=candidates, coarse_points=128,
                                progress=False)
    own = np.where(idx[:, 0] == q, d[:, 1], d[:, 0])  # a query's nearest other training shape
    threshold = float(np.median(own))
    out = {"train": len(train), "threshold_queries": len(q), "train_median_nearest_chamfer": threshold}
    if test is None or not len(test):
        return out
    d_test, i_test = nearest_references(test.points, train.points, k=1, candidates=candidates, coarse_points=128,
                                        progress=False)
    nearest = d_test[:, 0]
    sub = np.sort(rng.choice(len(test), size=min(check, len(test)), replace=False))
    d_all, i_all = nearest_references(test.points[sub], train.points, k=1, progress=False)
    out.update({
        "test": len(test),
        "test_near_train_share": float((nearest < threshold).mean()),
        "test_nearest_chamfer_median": float(np.median(nearest)),
        "test_exact_duplicates_of_train": int((nearest == 0).sum()),
        "nn_check": {"queries": len(sub), "same_neighbour_as_exhaustive": int((i_all[:, 0] == i_test[sub, 0]).sum())},
    })
    return out


def levels_of(out: Path) -> int:
    """The grid of the run's tokenized dataset (``OUT/tokenized``; 128 without one): what the
    structure check of meshes without a manifest needs for its merge radius."""
    from meshgpt_data.formats.tokenized import TokenizedDataset

    data = out / "tokenized"
    return TokenizedDataset(data).levels if (data / "index.json").is_file() else 128


def copies(out: Path, name: str, threshold: float | None) -> dict | None:
    """Near-copies among the samples of ``name`` (see the module docstring)."""
    from meshgpt_model.evaluate.shape_metrics import sample_items, sample_structures

    nov = read_json(out / f"novelty_{name}" / "novelty.json")
    folder = out / f"samples_{name}"
    if nov is None or threshold is None or not folder.is_dir():
        return None
    structures = sample_structures(folder, list(sample_items(folder)), levels_of(out))
    nearest = {s["sample"]: s["nearest"][0]["chamfer"] for s in nov["samples"]}
    valid = [nearest[k] for k, s in structures.items() if s["valid"] and k in nearest]
    every = list(nearest.values())
    return {
        "threshold": threshold,
        "copy_share": float(np.mean(np.array(valid) < threshold)) if valid else None,
        "copy_share_all": float(np.mean(np.array(every) < threshold)) if every else None,
        "valid_samples": len(valid),
        "nearest_chamfer_median": float(np.median(valid)) if valid else None,
    }


# --------------------------------------------------------------------------- methods and controls


def valid_by_faces(out: Path, name: str) -> dict[str, list[int]] | None:
    """``{faces: [valid, samples]}`` over the decoded samples of ``name`` (their manifest's
    structure records, keyed by the decoded face count), or None without a manifest (exported
    shapes)."""
    manifest = out / f"samples_{name}" / "manifest.jsonl"
    if not manifest.is_file():
        return None
    counts: dict[int, list[int]] = {}
    for line in manifest.read_text().splitlines():
        rec = json.loads(line) if line.strip() else {}
        structure = rec.get("structure") if isinstance(rec, dict) else None
        if not isinstance(structure, dict) or "faces" not in structure:
            continue
        row = counts.setdefault(int(structure["faces"]), [0, 0])
        row[0] += bool(structure.get("valid"))
        row[1] += 1
    return {str(k): counts[k] for k in sorted(counts)}


def method(out: Path, name: str, threshold: float | None) -> dict:
    """One method's (or control's) figures from its evaluate generation JSON and novelty."""
    gen = read_json(out / f"generation_{name}.json")
    if gen is None:
        return {"missing": True}
    if "error" in gen:
        return {"error": gen["error"]}
    structure = gen["structure"]["generated"]
    valid = gen.get("valid") or {}
    faces = structure.get("faces") or {}
    manifold = structure.get("manifold_edge_share") or {}
    vpf = structure.get("vertices_per_face") or {}
    c = copies(out, name, threshold) or {}
    return {
        "samples": structure["meshes"],
        "valid_share": structure["valid_share"],
        "valid_share_cleaned": structure.get("valid_share_cleaned"),
        "reasons": structure["reasons"],
        "manifold_edge_share_median": manifold.get("median"),
        "vertices_per_face_median": vpf.get("median"),
        "sample_faces_median": faces.get("median"),
        "cov": valid.get("cov"), "mmd": valid.get("mmd"), "one_nna": valid.get("1nna"),
        "all": {"cov": gen["cov"], "mmd": gen["mmd"], "one_nna": gen["1nna"]},
        "copy_share": c.get("copy_share"), "copy_share_all": c.get("copy_share_all"),
        "nearest_train_chamfer_median": c.get("nearest_chamfer_median"),
        "reference_structure": gen["structure"]["reference"],
        "unsampled": len(gen.get("invalid_samples", [])),
        "valid_by_faces": valid_by_faces(out, name),
    }


def check(value, op: str, target: float) -> bool:
    if value is None:
        return False
    return value >= target if op == ">=" else value <= target if op == "<=" else value < target


def sample_targets(m: dict, targets: dict) -> dict:
    """The sample-level targets (valid share, COV, 1-NNA, copies) for one method or control."""
    out = {}
    for key, (op, target) in targets.items():
        value = m.get(key)
        out[key] = {"value": value, "target": f"{op} {target}", "met": check(value, op, target)}
    return out


def write_soups(out: Path, folder: Path, seed: int = 0, source: str = "codes") -> int:
    """The negative control: one triangle soup per sample of ``source``, with that sample's
    decoded face count (at least 4), every corner uniform in the unit box. Returns the count."""
    from meshgpt_data.mesh.reading import obj_text

    manifest = out / f"samples_{source}" / "manifest.jsonl"
    counts = []
    for line in manifest.read_text().splitlines():
        rec = json.loads(line)
        counts.append(max(4, int((rec.get("structure") or {}).get("faces", rec.get("faces", 4)))))
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    for i, n in enumerate(counts):
        corners = rng.uniform(-0.5, 0.5, size=(n * 3, 3))
        (folder / f"soup-{i:04d}.obj").write_text(obj_text(corners, np.arange(n * 3).reshape(n, 3), "random soup"))
    return len(counts)


# --------------------------------------------------------------------------- the grid


def grid(out: Path, name: str = "codes", rows: int = 8) -> Path | None:
    """PNG: the first ``rows`` valid samples of ``name``, each beside its 3 nearest training shapes."""
    from meshgpt_model.evaluate.shape_metrics import sample_items, sample_structures

    nov = read_json(out / f"novelty_{name}" / "novelty.json")
    folder = out / f"samples_{name}"
    if nov is None or not folder.is_dir():
        return None
    import bpy  # noqa: F401  (before pymeshlab, which render may pull in)

    from meshgpt_data.blender.grid import render_grid
    from meshgpt_data.mesh.geometry import to_canonical_frame
    from meshgpt_data.mesh.reading import read_mesh
    from meshgpt_model.evaluate.shape_metrics import dataset_items

    structures = sample_structures(folder, list(sample_items(folder)), levels_of(out))
    train = {item[0]: item for item in dataset_items(out / "tokenized", "train")}
    cells = []
    for rec in nov["samples"]:
        if not structures.get(rec["sample"], {}).get("valid"):
            continue
        v, f = read_mesh(folder / rec["sample"])
        row = [(to_canonical_frame(v, "z"), f, f"{Path(rec['sample']).stem} ({len(f)} faces)")]
        for nb in rec["nearest"]:
            _, _, tv, tf = train[nb["id"]]
            row.append((to_canonical_frame(tv, "z"), tf, f"CD {nb['chamfer']:.4f}"))
        cells.append(row)
        if len(cells) == rows:
            break
    if not cells:
        return None
    path = out / "grid.png"
    render_grid(cells, path, cell_size=192, titles=["sample", "nearest train #1", "#2", "#3"])
    return path


def fmt(x, f="{:.2f}") -> str:
    return "–" if x is None else f.format(x)


def table_rows(rows: list[tuple[str, dict]], ae_accuracy: float | None,
               accuracies: dict[str, float | None] | None = None) -> list[str]:
    """Markdown rows: COV, MMD, 1-NNA over valid samples, then valid, edge-manifold share, faces,
    copies, the autoencoder's held-out triangle accuracy (``ae_accuracy`` on the MeshGPT row,
    ``accuracies[label]`` on others); and the same metrics over all samples."""
    lines = ["| Method | COV ↑ | MMD ↓ | 1-NNA | valid | valid after cleanup | edge uses on 2-face edges (median) | "
             "faces (median) | near-copies | AE test tri. acc. | COV / MMD / 1-NNA over all samples |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for label, m in rows:
        if "error" in m or "missing" in m:
            lines.append(f"| {label} | {m.get('error', 'not run')} | | | | | | | | | |")
            continue
        a = m["all"]
        acc = (fmt(ae_accuracy, "{:.1%}") if label.startswith("MeshGPT")
               else fmt(accuracies[label], "{:.1%}") if accuracies and label in accuracies else "")
        lines.append(f"| {label} | {fmt(m['cov'])} | {fmt(m['mmd'])} | {fmt(m['one_nna'])} | "
                     f"{fmt(m['valid_share'], '{:.0%}')} | {fmt(m.get('valid_share_cleaned'), '{:.0%}')} | "
                     f"{fmt(m['manifold_edge_share_median'])} | "
                     f"{fmt(m['sample_faces_median'], '{:.0f}')} | {fmt(m['copy_share'], '{:.0%}')} | {acc} | "
                     f"{fmt(a['cov'])} / {fmt(a['mmd'])} / {fmt(a['one_nna'])} |")
    return lines
