"""Benchmark of meshgpt_data.mesh.quantize: canonical ordering and face adjacency, one core.

Run: ``python bench/bench_quantize.py [--json] [--repeat N]``. Prints what it measured:

1. Throughput of ``quantize_mesh`` + ``face_adjacency`` (the work the tokenize stage and the
   training loader do per mesh) in input faces per second, at about 100, 1k, 10k and 100k faces,
   on a mix of shapes normalised to the unit box: icospheres, UV spheres, cylinders, subdivided
   boxes, an unwelded sphere (every face with its own three vertices, as ShapeNet's seams leave
   meshes) and a random triangle soup. Each figure is the best of ``--repeat`` timings.
2. ``face_adjacency`` against the dense all-pairs comparison public MeshGPT code uses (every
   face's three edges against every other face's, O(F^2) memory) at 800 faces, MeshGPT's limit;
   both must give the same pairs.

numpy's sorts are single-threaded, so nothing about threads is set: the figures are one core's.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import trimesh

from meshgpt_data.mesh.quantize import face_adjacency, quantize_mesh

SIZES = (100, 1_000, 10_000, 100_000)


def unit_box(vertices: np.ndarray) -> np.ndarray:
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    return (vertices - (lo + hi) / 2) / (hi - lo).max()


def shape_mix(n_faces: int, seed: int = 0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Meshes of about ``n_faces`` faces each, in the canonical frame."""
    rng = np.random.default_rng(seed)
    ico_level = int(np.clip(np.round(np.log(n_faces / 20) / np.log(4)), 0, 7))
    box = trimesh.creation.box()
    while len(box.faces) * 2 < n_faces:  # 12 * 4**k faces, nearest from below-ish
        box = box.subdivide()
    uv = max(3, round(np.sqrt(n_faces / 4)))
    meshes = {
        "icosphere": trimesh.creation.icosphere(subdivisions=ico_level),
        "uv_sphere": trimesh.creation.uv_sphere(count=[uv, uv]),
        "cylinder": trimesh.creation.cylinder(
            radius=0.2, height=1.0, sections=max(3, n_faces // 4)
        ),
        "box": box,
    }
    out = {k: (unit_box(np.asarray(m.vertices)), np.asarray(m.faces)) for k, m in meshes.items()}
    v, f = out["uv_sphere"]
    out["unwelded"] = (v[f].reshape(-1, 3), np.arange(3 * len(f)).reshape(-1, 3))
    soup = rng.uniform(-0.5, 0.5, (3 * n_faces, 3))
    out["soup"] = (soup, rng.permutation(3 * n_faces).reshape(-1, 3))
    return out


def best_time(fn, repeat: int, min_seconds: float = 0.05) -> float:
    """Seconds per call, best of ``repeat`` timings of a loop lasting at least ``min_seconds``."""
    fn()
    n = 1
    while True:
        t = time.perf_counter()
        for _ in range(n):
            fn()
        dt = time.perf_counter() - t
        if dt >= min_seconds:
            break
        n *= 2
    best = dt / n
    for _ in range(repeat - 1):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t) / n)
    return best


def throughput(repeat: int) -> list[dict]:
    rows = []
    for size in SIZES:
        for name, (v, f) in shape_mix(size).items():
            qv, qf = quantize_mesh(v, f)
            t_quantize = best_time(lambda v=v, f=f: quantize_mesh(v, f), repeat)
            t_adjacency = best_time(lambda qf=qf: face_adjacency(qf), repeat)
            t_both = best_time(lambda v=v, f=f: face_adjacency(quantize_mesh(v, f)[1]), repeat)
            rows.append(
                dict(
                    size=size,
                    shape=name,
                    faces_in=len(f),
                    faces_out=len(qf),
                    vertices_in=len(v),
                    vertices_out=len(qv),
                    quantize_s=t_quantize,
                    adjacency_s=t_adjacency,
                    total_s=t_both,
                    faces_per_s=len(f) / t_both,
                )
            )
    return rows


def dense_face_adjacency(faces: np.ndarray) -> np.ndarray:
    """All-pairs reference: compare each face's three edges with every other face's."""
    f = np.asarray(faces)
    edges = np.sort(np.stack([f, np.roll(f, -1, axis=1)], axis=2), axis=2)  # (F, 3, 2)
    shared = (edges[:, None, :, None, :] == edges[None, :, None, :, :]).all(-1).any((2, 3))
    return np.argwhere(np.triu(shared, 1)).astype(np.int32)  # (F, F, 3, 3, 2) bools above


def dense_comparison(repeat: int) -> dict:
    sphere = trimesh.creation.uv_sphere(count=[12, 20])  # 800 faces
    _, qf = quantize_mesh(unit_box(np.asarray(sphere.vertices)), np.asarray(sphere.faces))
    assert np.array_equal(face_adjacency(qf), dense_face_adjacency(qf))
    t_sorted = best_time(lambda: face_adjacency(qf), repeat)
    t_dense = best_time(lambda: dense_face_adjacency(qf), repeat)
    return dict(
        faces=len(qf),
        pairs=len(face_adjacency(qf)),
        sorted_s=t_sorted,
        dense_s=t_dense,
        speedup=t_dense / t_sorted,
        dense_bytes=len(qf) ** 2 * 9 * 2,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--repeat", type=int, default=5, help="timings per figure (best kept)")
    args = parser.parse_args()

    report = dict(
        numpy=np.__version__,
        python=platform.python_version(),
        machine=platform.machine(),
        processor=platform.processor() or platform.machine(),
        throughput=throughput(args.repeat),
        dense_800=dense_comparison(args.repeat),
    )
    # Per size, over shapes: the median and the slowest shape's rate. (Not total faces over
    # total time: the dense cylinder collapses to a few hundred faces at 7 bits and would
    # dominate such a figure.)
    rates: dict[int, list[float]] = {}
    for row in report["throughput"]:
        rates.setdefault(row["size"], []).append(row["faces_per_s"])
    report["faces_per_s_by_size"] = {
        size: dict(median=float(np.median(r)), slowest=float(min(r))) for size, r in rates.items()
    }

    if args.json:
        print(json.dumps(report, indent=2))
        return
    print(f"numpy {report['numpy']}, Python {report['python']}, {report['machine']}, one core")
    print("quantize_mesh + face_adjacency, best of", args.repeat)
    header = (
        f"{'size':>7} {'shape':<10} {'faces in':>9} {'faces out':>9} {'quantize':>10} "
        f"{'adjacency':>10} {'total':>10} {'faces/s':>11}"
    )
    print(header)
    for r in report["throughput"]:
        print(
            f"{r['size']:>7} {r['shape']:<10} {r['faces_in']:>9} {r['faces_out']:>9} "
            f"{r['quantize_s'] * 1e3:>8.3f}ms {r['adjacency_s'] * 1e3:>8.3f}ms "
            f"{r['total_s'] * 1e3:>8.3f}ms {r['faces_per_s']:>11,.0f}"
        )
    print("faces/s over the shapes of each size:")
    for size, r in report["faces_per_s_by_size"].items():
        print(f"{size:>7} faces: median {r['median']:>12,.0f}   slowest {r['slowest']:>12,.0f}")
    d = report["dense_800"]
    print(
        f"face_adjacency at {d['faces']} faces ({d['pairs']} pairs): sorted edges "
        f"{d['sorted_s'] * 1e3:.3f} ms, dense all-pairs {d['dense_s'] * 1e3:.3f} ms "
        f"({d['speedup']:.0f}x; the dense way holds {d['dense_bytes'] / 1e6:.1f} MB of bools)"
    )


if __name__ == "__main__":
    main()
