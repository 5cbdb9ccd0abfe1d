"""What a very large source file costs a decimate worker, without and with ``max_source_faces``.

    python bench/bench_large_source.py [--faces 2000000] [--angles 1] [--json]

Writes a bumpy height-field OBJ with ``--faces`` triangles, then, each in a fresh spawned process
with bpy and pymeshlab loaded as in a real worker:

* *before* (``max_source_faces=0``): read + clean + normalise (``load_clean_mesh``), then the
  dissolve of the first ``--angles`` angles of the sweep (a full 60-angle sweep is that times 60);
* *after* (the default ``max_source_faces``): ``process_model`` on the same file, which rejects it
  as ``too_large`` from a face count of the file's bytes, before parsing.

Prints seconds and peak RSS (``ru_maxrss``) of each, and the RSS of a worker that has only
imported bpy and pymeshlab.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import resource
import tempfile
import time
from pathlib import Path

import numpy as np


def write_obj(path: Path, faces: int) -> None:
    n = int(np.ceil(np.sqrt(faces / 2))) + 1  # (n-1)^2 quads, two triangles each
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    z = 0.02 * np.sin(40 * x) * np.cos(40 * y)
    v = np.stack([x, z, y], -1).reshape(-1, 3)  # Y-up, as ShapeNet
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])[:faces] + 1
    with open(path, "w") as out:
        np.savetxt(out, v, fmt="v %.6f %.6f %.6f")
        np.savetxt(out, f, fmt="f %d %d %d")


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _vm_peak_mb() -> float:
    """Peak address space (what ``--worker-memory``/RLIMIT_AS limits), Linux only."""
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) / 1024 for line in f if line.startswith("VmPeak:"))
    except (OSError, StopIteration):
        return float("nan")


def _before(path: str, n_angles: int) -> dict:
    import bpy  # noqa: F401
    import pymeshlab  # noqa: F401

    from meshgpt_data.blender import dissolve
    from meshgpt_data.decimate.config import DecimateConfig
    from meshgpt_data.mesh.reading import load_clean_mesh

    base = _rss_mb()
    config = DecimateConfig()
    t = time.perf_counter()
    v, f, counts = load_clean_mesh(path, max_source_faces=0)
    load_s = time.perf_counter() - t
    load_rss = _rss_mb()
    t = time.perf_counter()
    for _ in dissolve.dissolve_sweep(
        v.astype("float32"), f.astype("int32"), config.angles[:n_angles], config.delimit,
        config.use_dissolve_boundaries, config.quad_method, config.ngon_method,
    ):
        pass
    sweep_s = time.perf_counter() - t
    return {"source_faces": counts[0], "imports_rss_mb": round(base), "load_s": round(load_s, 2),
            "load_peak_rss_mb": round(load_rss), "angles": n_angles,
            "dissolve_s_per_angle": round(sweep_s / n_angles, 2), "peak_rss_mb": round(_rss_mb()),
            "peak_address_space_mb": round(_vm_peak_mb())}


def _after(path: str) -> dict:
    import bpy  # noqa: F401
    import pymeshlab  # noqa: F401

    from meshgpt_data.decimate.config import DecimateConfig
    from meshgpt_data.decimate.discovery import ModelEntry
    from meshgpt_data.decimate.process import process_model

    base = _rss_mb()
    config = DecimateConfig()
    p = Path(path)
    t = time.perf_counter()
    result = process_model(ModelEntry("big", "", p.name), str(p.parent), config)
    return {"max_source_faces": config.max_source_faces, "imports_rss_mb": round(base),
            "reason": result.reason, "detail": result.detail,
            "seconds": round(time.perf_counter() - t, 3), "peak_rss_mb": round(_rss_mb()),
            "peak_address_space_mb": round(_vm_peak_mb())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--faces", type=int, default=2_000_000)
    parser.add_argument("--angles", type=int, default=1)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    ctx = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "big.obj"
        write_obj(path, args.faces)
        report = {"faces": args.faces, "file_mb": round(path.stat().st_size / 2**20, 1)}
        with ctx.Pool(1, maxtasksperchild=1) as pool:
            report["after"] = pool.apply(_after, (str(path),))
        with ctx.Pool(1, maxtasksperchild=1) as pool:
            report["before"] = pool.apply(_before, (str(path), args.angles))
    if args.json:
        print(json.dumps(report))
    else:
        for k, v in report.items():
            print(f"{k}: {v}")


if __name__ == "__main__":
    main()
