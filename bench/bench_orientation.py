"""Yield and orientation of the decimate stage under each dissolve setting, on real meshes as
given and with 30 % of their faces reversed on purpose.

    python bench/bench_orientation.py [SRC] [--flip 0.3] [--lift N] [--json]

Without SRC: the sample tree (12 models) plus pymeshlab's real meshes (airplane, bone, cow,
bunny10k) and Blender's Suzanne. For every model, as given and with a seeded 30 % of its faces
reversed, and for each setting (``delimit`` {NORMAL} or empty, source reorientation on or off)
it reports the faces left by a 5° dissolve, whether the paper's selection keeps the model, the
faces of its selected variant, and the orientation agreement of every stored variant with the
consistently wound source, measured by trimesh (independent of the code under test): the area
share of faces whose winding agrees with the source faces nearest to points spread over them.
The paper's 800-face limit rejects the big real meshes; ``--lift N`` reruns the models it
rejects with a limit of N faces (slow: minutes per model and setting on 10k-face meshes).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import bpy  # noqa: F401  (bpy before pymeshlab)
import numpy as np

SETTINGS = {
    "NORMAL, as given": dict(delimit=("NORMAL",), reorient_source=False),
    "empty, as given": dict(delimit=(), reorient_source=False),
    "NORMAL, reoriented": dict(delimit=("NORMAL",), reorient_source=True),
    "empty, reoriented (default)": dict(delimit=(), reorient_source=True),
}

#: Where the checker looks under each face: centroid, near each corner, between.
_BARY = np.array(
    [[1 / 3] * 3, [0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.1, 0.8],
     [0.6, 0.2, 0.2], [0.2, 0.6, 0.2], [0.2, 0.2, 0.6]]
)


def agreement(source_v, source_f, v, f) -> float:
    """Area share of the faces of ``(v, f)`` wound like the source surface under them (trimesh)."""
    import trimesh
    from trimesh.proximity import closest_point

    src = trimesh.Trimesh(np.asarray(source_v, float), np.asarray(source_f), process=False)
    tri = np.asarray(v, float)[np.asarray(f)]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(n, axis=1)
    n = n / np.maximum(area, 1e-30)[:, None]
    points = np.einsum("kc,fcd->fkd", _BARY, tri).reshape(-1, 3)
    _, _, nearest = closest_point(src, points)
    vote = (np.repeat(n, len(_BARY), 0) * src.face_normals[nearest]).sum(1).reshape(len(tri), -1)
    return float(area[vote.mean(1) > 0].sum() / area.sum())


def default_tree(tmp: Path) -> Path:
    import bmesh
    import trimesh

    from meshgpt_data.toolkit.bench import default_bench_tree

    root = default_bench_tree(tmp)
    bm = bmesh.new()
    bmesh.ops.create_monkey(bm)
    bmesh.ops.triangulate(bm, faces=bm.faces[:])
    v = np.array([x.co[:] for x in bm.verts])
    f = np.array([[loop.vert.index for loop in face.loops] for face in bm.faces])
    bm.free()
    # Suzanne is z-up; the tree is read as y-up, so store her y-up (a proper rotation)
    trimesh.Trimesh(v[:, [1, 2, 0]], f, process=False).export(root / "real" / "suzanne.obj")
    return root


def flipped_copy(src: Path, dst: Path, share: float, seed: int = 0) -> None:
    """``dst``: the mesh of ``src`` (triangles as read) with ``share`` of its faces reversed."""
    import trimesh

    from meshgpt_data.mesh.reading import read_mesh

    v, f = read_mesh(src)
    rng = np.random.default_rng(seed)
    pick = rng.random(len(f)) < share
    f = f.copy()
    f[pick] = f[pick][:, ::-1]
    dst.parent.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(v, f, process=False).export(dst.with_suffix(".obj"))


def measure(root: Path, flip: float, lift: int = 0) -> list[dict]:
    from meshgpt_data.blender import dissolve
    from meshgpt_data.decimate.config import DecimateConfig
    from meshgpt_data.decimate.discovery import discover
    from meshgpt_data.decimate.process import process_model
    from meshgpt_data.mesh.geometry import clean_mesh, make_winding_consistent
    from meshgpt_data.mesh.reading import load_clean_mesh

    rows = []
    with tempfile.TemporaryDirectory(prefix="meshgpt-orient-") as tmp:
        flipped_root = Path(tmp) / "flipped"
        entries = discover(root)
        for e in entries:
            flipped_copy(root / e.path, flipped_root / e.path, flip)
        for e in entries:
            truth_v, truth_f, _ = load_clean_mesh(root / e.path)
            for label, tree in (("as given", root), (f"{flip:.0%} flipped", flipped_root)):
                path = e.path if tree is root else str(Path(e.path).with_suffix(".obj"))
                [entry] = [x for x in discover(tree) if x.path == path]
                for name, kw in SETTINGS.items():
                    row = {"model": e.id, "source": label, "setting": name,
                           "source_faces": int(len(truth_f))}
                    v, f, _ = load_clean_mesh(tree / path)
                    if kw["reorient_source"]:
                        f, _ = make_winding_consistent(v, f)
                    [(_, dv, df)] = dissolve.dissolve_sweep(
                        v.astype("float32"), f.astype("int32"), [5.0], delimit=kw["delimit"]
                    )
                    row["faces_at_5deg"] = int(len(clean_mesh(dv, df, 0.0, 1e-12)[1]))
                    for limit in (800, lift) if lift else (800,):
                        config = DecimateConfig(max_faces=limit, **kw)
                        result = process_model(entry, tree, config)
                        tag = "" if limit == 800 else "_lifted"
                        row["kept" + tag] = result.kept
                        if result.kept:
                            ag = [agreement(truth_v, truth_f, x.vertices, x.faces)
                                  for x in result.variants]
                            row["selected_faces" + tag] = int(len(result.variants[0].faces))
                            row["variants" + tag] = len(ag)
                            row["min_agreement" + tag] = round(min(ag), 4)
                        if result.kept and limit == 800:
                            break  # lifting the limit changes nothing for a kept model
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src", nargs="?", type=Path)
    parser.add_argument("--flip", type=float, default=0.3, help="share of faces to reverse")
    parser.add_argument("--lift", type=int, default=0, help="face limit for a second run of "
                        "the models the paper's limit rejects (0: no second run)")
    parser.add_argument("--json", action="store_true", help="only the JSON rows")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="meshgpt-orient-src-") as tmp:
        root = args.src or default_tree(Path(tmp))
        rows = measure(root, args.flip, args.lift)
    if args.json:
        return
    print()
    for source in ("as given", f"{args.flip:.0%} flipped"):
        print(f"== sources {source}: {len(rows) // 2 // len(SETTINGS)} models")
        for name in SETTINGS:
            sel = [r for r in rows if r["source"] == source and r["setting"] == name]
            kept = [r for r in sel if r["kept"]]
            kept_nl = [r for r in sel if r.get("kept_lifted", r["kept"])]
            ag = [r.get("min_agreement", r.get("min_agreement_lifted")) for r in kept_nl]
            print(
                f"{name:30s} faces at 5° {sum(r['faces_at_5deg'] for r in sel):7d}  "
                f"kept {len(kept):2d}/{len(sel)} (selected faces "
                f"{sum(r['selected_faces'] for r in kept)})  "
                + (f"kept with the limit lifted {len(kept_nl)}  " if args.lift else "")
                + f"worst stored agreement {min(ag) if ag else float('nan'):.4f}"
            )


if __name__ == "__main__":
    main()
