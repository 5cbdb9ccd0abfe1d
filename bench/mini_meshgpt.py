"""The mini MeshGPT benchmark's summary: reads what pipelines/mini_meshgpt.sh wrote under OUT,
writes OUT/table.md (the paper's Table 3 layout), OUT/grid.png (samples beside their nearest
training shapes) and OUT/summary.json, and prints that JSON on stdout (one object).

    python bench/mini_meshgpt.py OUT            # summarise a finished (or partial) run
    python bench/mini_meshgpt.py OUT --run      # run the pipeline (bash pipelines/mini_meshgpt.sh OUT), which summarises

Validity of a sample (the issue's definition): it decodes to at least 4 faces and the decoded
triangle soup has no degenerate and no duplicate faces, counted on the raw decoded faces (the
sample's token count) against the faces left after welding, checked again on the written OBJ with
trimesh. "Copies": samples whose nearest training shape (novelty, [0,1]^3 per axis) lies within
the training set's own median nearest-neighbour Chamfer distance (same normalisation, points and
seed; up to 128 training shapes as queries against all training shapes, themselves excluded).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
METHODS = {"codes": "MeshGPT (learned tokens)", "coordinates": "w/o Learned Tokens (coordinates)"}
#: The paper's Table 3 (ShapeNet chairs) for reference; not measured here.
PAPER = {"codes": {"cov": 43.28, "mmd": 3.29, "1nna": 75.51}, "coordinates": {"cov": 27.50, "mmd": 4.51, "1nna": 93.15}}
TARGETS = {"ae_test_triangle_accuracy": 0.95, "valid_fraction": 0.95, "cov": 40.0, "1nna": 80.0, "copy_fraction": 0.25}


def _json(path: Path):
    return json.loads(path.read_text()) if path.is_file() else None


def validity(out: Path, name: str) -> dict | None:
    """Per-sample validity of OUT/samples_<name> (see the module docstring)."""
    import trimesh

    folder = out / f"samples_{name}"
    manifest = folder / "manifest.jsonl"
    config = _json(out / f"gpt_{name}" / "checkpoint" / "config.json")
    if not manifest.is_file() or config is None:
        return None
    gpt = config["gpt"]
    per_face = gpt["codes_per_face"] if gpt["tokens"] == "codes" else 9
    valid, records = 0, []
    for line in manifest.read_text().splitlines():
        rec = json.loads(line)
        tokens = rec["tokens"] - (1 if rec["ended"] else 0)
        raw = tokens // per_face
        mesh = trimesh.load(folder / rec["file"], force="mesh", process=False)
        faces = np.asarray(mesh.faces) if len(mesh.faces) else np.zeros((0, 3), int)
        degenerate = int((np.asarray(mesh.area_faces) <= 0).sum()) if len(faces) else 0
        duplicate = len(faces) - len(np.unique(np.sort(faces, axis=1), axis=0)) if len(faces) else 0
        ok = raw >= 4 and len(faces) == raw and degenerate == 0 and duplicate == 0 and rec["ended"]
        valid += ok
        records.append({"file": rec["file"], "raw_faces": raw, "faces": len(faces), "ended": rec["ended"], "valid": bool(ok)})
    n = len(records)
    return {"samples": n, "valid": valid, "valid_fraction": valid / n if n else 0.0,
            "ended": sum(r["ended"] for r in records), "mean_raw_faces": float(np.mean([r["raw_faces"] for r in records])) if n else 0.0,
            "dropped_faces": int(sum(r["raw_faces"] - r["faces"] for r in records))}


def train_median_nn(data: Path, queries: int = 128, seed: int = 0, points: int = 2048) -> float:
    """Median Chamfer distance from a training shape to its nearest other training shape."""
    from meshgpt_model.evaluate.shape_metrics import build_point_set, chamfer_matrix, dataset_items

    ref = build_point_set(list(dataset_items(data, "train")), points, "per-axis", seed, False, "train")
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(ref), size=min(queries, len(ref)), replace=False))
    d = chamfer_matrix(ref.points[idx], ref.points, "cpu", None, False, "train x train")
    d[np.arange(len(idx)), idx] = np.inf
    return float(np.median(d.min(axis=1)))


def copies(out: Path, name: str, threshold: float) -> dict | None:
    nov = _json(out / f"novelty_{name}" / "novelty.json")
    if nov is None:
        return None
    nearest = np.array([s["nearest"][0]["chamfer"] for s in nov["samples"]])
    return {"threshold": threshold, "copies": int((nearest <= threshold).sum()), "samples": len(nearest),
            "copy_fraction": float((nearest <= threshold).mean()) if len(nearest) else 0.0,
            "nearest_median": float(np.median(nearest)) if len(nearest) else None}


def grid(out: Path, name: str = "codes", rows: int = 8) -> Path | None:
    """PNG: the first ``rows`` valid samples, each beside its 3 nearest training shapes."""
    nov = _json(out / f"novelty_{name}" / "novelty.json")
    if nov is None:
        return None
    import bpy  # noqa: F401  (before pymeshlab, which render may pull in)

    from meshgpt_data.blender.grid import render_grid
    from meshgpt_data.mesh.geometry import to_canonical_frame
    from meshgpt_data.mesh.reading import read_mesh
    from meshgpt_model.evaluate.shape_metrics import dataset_items

    train = {item[0]: item for item in dataset_items(out / "tokenized", "train")}
    cells = []
    for rec in nov["samples"]:
        v, f = read_mesh(out / f"samples_{name}" / rec["sample"])
        if len(f) < 4:
            continue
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


def table(summary: dict) -> str:
    lines = ["| Method | COV ↑ | MMD ↓ | 1-NNA | valid | copies | AE test tri. acc. |", "|---|---:|---:|---:|---:|---:|---:|"]
    ae = summary.get("autoencoder", {}).get("test", {}) or {}
    for key, label in reversed(list(METHODS.items())):
        m = summary["methods"].get(key) or {}
        g = m.get("generation") or {}
        v = m.get("validity") or {}
        c = m.get("copies") or {}
        fmt = lambda x, f="{:.2f}": "–" if x is None else f.format(x)  # noqa: E731
        lines.append(f"| {label} | {fmt(g.get('cov'))} | {fmt(g.get('mmd'))} | {fmt(g.get('1nna'))} | "
                     f"{fmt(v.get('valid_fraction'), '{:.0%}')} | {fmt(c.get('copy_fraction'), '{:.0%}')} | "
                     f"{fmt(ae.get('triangle_accuracy'), '{:.1%}')} |")
    lines.append("| *paper, ShapeNet chairs: w/o Learned Tokens* | *27.50* | *4.51* | *93.15* | | | |")
    lines.append("| *paper, ShapeNet chairs: MeshGPT* | *43.28* | *3.29* | *75.51* | | | *98.49 %* |")
    s = summary
    ref = (s["methods"].get("codes") or {}).get("generation") or {}
    lines += ["", f"Mini benchmark (pipelines/mini_meshgpt.sh): {s.get('counts', {}).get('test', '?')} test / "
              f"{s.get('counts', {}).get('train', '?')} train shapes of 4 procedural categories; "
              f"{ref.get('generated', '?')} samples per method, unconditional, vs the whole test split; "
              "MMD x 10^3, COV and 1-NNA in %, Chamfer on 2048 points (longest side 1). "
              "valid: >= 4 faces, none degenerate or duplicate, ended with END; copies: nearest training "
              "shape closer than the training set's own median nearest-neighbour distance."]
    return "\n".join(lines) + "\n"


def summarise(out: Path, grid_rows: int = 8) -> dict:
    from meshgpt_data.formats.tokenized import TokenizedDataset

    stages = {p.name: int(p.read_text() or 0) for p in sorted((out / ".done").glob("*"))} if (out / ".done").is_dir() else {}
    summary: dict = {"out": str(out), "stages_seconds": stages, "total_seconds": sum(stages.values()),
                     "machine": {"cpus": os.cpu_count(), "load_average_1min_at_summary": os.getloadavg()[0]}}
    if (out / "tokenized" / "index.json").is_file():
        ds = TokenizedDataset(out / "tokenized")
        splits = [m.split for m in ds]
        summary["counts"] = {k: splits.count(k) for k in sorted(set(splits))}
    summary["autoencoder"] = {"test": _json(out / "ae_test.json"), "train": _json(out / "ae_train.json")}
    for name in ("ae", "gpt_codes", "gpt_coordinates"):
        state = _json(out / name / "checkpoint" / "trainer.json")
        if state:
            summary.setdefault("training_steps", {})[name] = state["step"]
    threshold = train_median_nn(out / "tokenized") if (out / "tokenized" / "index.json").is_file() else None
    summary["train_median_nearest_chamfer"] = threshold
    summary["methods"] = {}
    for name in METHODS:
        gen = _json(out / f"generation_{name}.json")
        summary["methods"][name] = {
            "generation": None if gen is None or "error" in gen else {k: gen[k] for k in ("cov", "mmd", "1nna", "mean_vertices", "mean_faces", "generated", "reference")},
            "generation_error": gen.get("error") if gen else None,
            "validity": validity(out, name),
            "copies": copies(out, name, threshold) if threshold is not None else None,
        }
    codes, coords = summary["methods"]["codes"], summary["methods"]["coordinates"]
    t = {}
    ae = summary["autoencoder"]["test"]
    if ae:
        t["ae_test_triangle_accuracy"] = {"value": ae["triangle_accuracy"], "target": ">= 0.95", "met": ae["triangle_accuracy"] >= 0.95}
    if codes["validity"]:
        f = codes["validity"]["valid_fraction"]
        t["valid_fraction"] = {"value": f, "target": ">= 0.95", "met": f >= 0.95}
    g = codes["generation"]
    if g:
        t["cov"] = {"value": g["cov"], "target": ">= 40", "met": g["cov"] >= 40}
        t["1nna"] = {"value": g["1nna"], "target": "<= 80", "met": g["1nna"] <= 80}
        if coords["generation"]:
            c = coords["generation"]
            t["learned_beats_coordinates"] = {"value": {"cov": [g["cov"], c["cov"]], "mmd": [g["mmd"], c["mmd"]], "1nna": [g["1nna"], c["1nna"]]},
                                              "target": "codes better on COV, MMD and 1-NNA",
                                              "met": g["cov"] > c["cov"] and g["mmd"] < c["mmd"] and g["1nna"] < c["1nna"]}
    if codes["copies"]:
        f = codes["copies"]["copy_fraction"]
        t["not_copies"] = {"value": f, "target": "< 0.25", "met": f < 0.25}
    summary["targets"] = t
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(table(summary))
    try:
        path = grid(out, rows=grid_rows) if grid_rows else None
        summary["grid"] = str(path) if path else None
    except Exception as e:  # noqa: BLE001  (the figures matter more than the picture)
        summary["grid"] = f"failed: {type(e).__name__}: {e}"
    (out / "summary.json").write_text(json.dumps(summary) + "\n")
    return summary


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path)
    p.add_argument("--run", action="store_true", help="run pipelines/mini_meshgpt.sh OUT (it ends with this summary)")
    p.add_argument("--grid-rows", type=int, default=8, help="samples in grid.png (0: no grid)")
    p.add_argument("--quiet", action="store_true", help="write summary.json without printing it")
    args = p.parse_args()
    if args.run:
        r = subprocess.run(["bash", str(ROOT / "pipelines" / "mini_meshgpt.sh"), str(args.out)], check=True,
                           stdout=subprocess.PIPE, text=True)
        print(r.stdout.strip().splitlines()[-1])
        return
    sys.path.insert(0, str(ROOT))
    try:
        import bpy  # noqa: F401  (before anything that may load pymeshlab; the grid renders with it)
    except ImportError:
        pass
    summary = summarise(args.out, args.grid_rows)
    if not args.quiet:
        print(json.dumps(summary))


if __name__ == "__main__":
    main()
