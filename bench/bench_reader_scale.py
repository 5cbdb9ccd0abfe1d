"""The tokenized reader at ShapeNet scale: peak RSS and stored-access rate with a bounded cache.

    python bench/bench_reader_scale.py [--models 6000] [--variants 5] [--faces 800]
        [--shard-models 256] [--cache-mb 256] [--seconds 10] [--json] [--keep DIR]

Writes a synthetic tokenized dataset (``--models`` x ``--variants`` meshes of ``--faces``
faces: 30,000 meshes of 800 faces by default, in shards of ``--shard-models`` models like the
decimate default), then reads it, each case in a fresh process (so each peak RSS is its own):

* ``random``: uniformly random positions over every mesh (``variant="all"``), LRU cache of
  ``--cache-mb``: the order a plain ``RandomSampler`` gives;
* ``block``: the random order of :meth:`TokenizedDataset.block_order` (a few shards at a time),
  same cache: one full pass over all meshes, then more passes until ``--seconds``;
* ``unbounded``: uniform random with a cache that holds everything (the old behaviour);
* ``loader-sampler`` and ``loader-shuffle``: a torch ``DataLoader`` over
  ``MeshTokenDataset(variant="all")`` (batches of 8 padded by ``collate_meshes``, no worker
  processes), ordered by ``BlockShuffleSampler`` (what ``MeshTokenDataset.loader(shuffle=True)``
  gives) or by ``shuffle=True`` (torch's ``RandomSampler``), same cache.

``--no-verify`` opens the datasets with ``verify=False``: the shards' checksums are then not
checked at their first load (the default checks them once per shard and process).

Each reports meshes per wall-clock second and per CPU second of the process (the two differ on
a busy machine), every access building a ``TokenizedMesh`` (five array slices) and copying its
five arrays (so every stored byte is read, memory-mapped or not); shard reads,
cache hits and the process's peak RSS (``ru_maxrss``), including Python, numpy and zarr.
Goal: peak RSS < 1 GB per process at >= 50k meshes/s stored access.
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


def base_mesh(faces: int) -> tuple[np.ndarray, np.ndarray]:
    """A bumpy grid with ``faces`` triangles: float vertices (V, 3) and faces (F, 3)."""
    n = int(np.ceil(np.sqrt(faces / 2))) + 1
    x, y = np.meshgrid(np.linspace(-0.5, 0.5, n), np.linspace(-0.5, 0.5, n))
    v = np.stack([x, y, 0.05 * np.sin(8 * x) * np.cos(8 * y)], -1).reshape(-1, 3)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])[:faces]
    used = np.unique(f)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def write_dataset(root: Path, models: int, variants: int, faces: int, shard_models: int,
                  compression: str = "none") -> dict:
    """A tokenized dataset of synthetic meshes; every mesh differs (jittered, randomly rotated
    bumpy grid, quantized and ordered by the canonical code)."""
    from meshgpt_data.formats import spec as fmt
    from meshgpt_data.formats.writer import write_group
    from meshgpt_data.mesh.quantize import face_adjacency, quantize_mesh
    from meshgpt_data.tokenize.stage import tokenized_compressors

    rng = np.random.default_rng(0)
    v0, f0 = base_mesh(faces)
    (root / fmt.SHARDS_DIR).mkdir(parents=True)
    shards, total_bytes = [], 0
    for k, first in enumerate(range(0, models, shard_models)):
        ids = [f"03001627/m{m:06d}" for m in range(first, min(first + shard_models, models))]
        parts: dict[str, list] = {n: [] for n in ("q", "f", "e", "fv", "ff")}
        for _ in ids:
            angle = rng.uniform(0, 2 * np.pi)
            rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
            for _ in range(variants):
                fv = (v0 @ rot.T + rng.normal(0, 0.002, v0.shape)).astype(np.float32)
                fv /= np.abs(fv).max() * 2.0
                q, f = quantize_mesh(fv, f0)
                parts["q"].append(q), parts["f"].append(f), parts["e"].append(face_adjacency(f))
                parts["fv"].append(fv), parts["ff"].append(f0.astype(np.int32))

        def offsets(xs):
            return np.concatenate([[0], np.cumsum([len(x) for x in xs])]).astype(np.int64)

        n = len(parts["q"])
        arrays = {
            "model_split": np.zeros(len(ids), np.uint8),
            "model_source_faces": np.full(len(ids), faces, np.int32),
            "model_mesh_offsets": np.arange(0, n + 1, variants, dtype=np.int64),
            "mesh_variant": np.tile(np.r_[0, np.ones(variants - 1)], len(ids)).astype(np.uint8),
            "mesh_angle": np.tile(np.arange(variants), len(ids)).astype(np.float32),
            "mesh_hausdorff": np.zeros(n),
            "mesh_vertex_offsets": offsets(parts["q"]),
            "mesh_face_offsets": offsets(parts["f"]),
            "mesh_adjacency_offsets": offsets(parts["e"]),
            "mesh_float_vertex_offsets": offsets(parts["fv"]),
            "mesh_float_face_offsets": offsets(parts["ff"]),
            "vertices": np.concatenate(parts["q"]).astype(np.uint8),
            "faces": np.concatenate(parts["f"]).astype(np.int32),
            "adjacency": np.concatenate(parts["e"]).astype(np.int32),
            "float_vertices": np.concatenate(parts["fv"]),
            "float_faces": np.concatenate(parts["ff"]),
        }
        name = fmt.shard_name(k)
        attrs = {"format": fmt.TOKENIZED_FORMAT_NAME, "version": fmt.TOKENIZED_FORMAT_VERSION,
                 "shard": name, "levels": 128, "model_ids": ids, "model_categories": ["chair"] * len(ids),
                 "rejections": [], "dropped_variants": []}
        write_group(root / fmt.SHARDS_DIR / f"{name}.zarr", arrays, attrs, tokenized_compressors(compression))
        total_bytes += sum(a.nbytes for a in arrays.values())
        shards.append({"name": name, "path": f"{fmt.SHARDS_DIR}/{name}.zarr", "models": len(ids), "meshes": n})
    index = {"format": fmt.TOKENIZED_FORMAT_NAME, "version": fmt.TOKENIZED_FORMAT_VERSION,
             "stage": "tokenize", "config": {"levels": 128}, "complete": True, "shards": shards}
    fmt.atomic_write_text(root / fmt.INDEX_FILE, json.dumps(index) + "\n")
    disk = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
    return {"shards": len(shards), "meshes": models * variants, "array_mb": round(total_bytes / 2**20),
            "disk_mb": round(disk / 2**20)}


FIELDS = ("vertices", "faces", "adjacency", "float_vertices", "float_faces")


def _loader_case(ds, case: str, seconds: float) -> tuple[int, int]:
    """Meshes through a DataLoader in ``seconds`` (whole passes or until the time is up)."""
    from torch.utils.data import DataLoader

    from meshgpt_model.train.data import BlockShuffleSampler, MeshTokenDataset, collate_meshes

    data = MeshTokenDataset(ds, variant="all")
    done, passes, start = 0, 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        if case == "loader-sampler":
            sampler = BlockShuffleSampler(data, seed=0)
            sampler.set_epoch(passes)
            loader = DataLoader(data, batch_size=8, sampler=sampler, collate_fn=collate_meshes)
        else:
            loader = DataLoader(data, batch_size=8, shuffle=True, collate_fn=collate_meshes)
        for batch in loader:
            done += len(batch["index"])
            if time.perf_counter() - start >= seconds:
                break
        passes += 1
    return done, passes


def _case(path: str, case: str, cache_mb: int, seconds: float, verify: bool = True) -> dict:
    from meshgpt_data.formats.tokenized import TokenizedDataset

    budget = (1 << 50) if case == "unbounded" else cache_mb << 20
    t = time.perf_counter()
    ds = TokenizedDataset(path, variant="all", cache_bytes=budget, verify=verify)
    open_s = time.perf_counter() - t
    rng = np.random.default_rng(0)
    done, passes, start, cpu = 0, 0, time.perf_counter(), time.process_time()
    if case.startswith("loader-"):
        done, passes = _loader_case(ds, case, seconds)
    while not case.startswith("loader-") and time.perf_counter() - start < seconds:
        if case == "block":
            order = ds.block_order(seed=passes)
            passes += 1
        else:
            order = rng.integers(0, len(ds), 4096)
        for i in order:
            mesh = ds[int(i)]
            for name in FIELDS:  # touch every byte, as any consumer (collate, augmentation) does
                getattr(mesh, name).copy()
        done += len(order)
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    return {"case": case, "verify": verify, "cache_mb": None if case == "unbounded" else cache_mb,
            "open_s": round(open_s, 3), "accesses": done, "passes": passes if case in ("block", "loader-sampler") else None,
            "meshes_per_s": round(done / elapsed), "meshes_per_cpu_s": round(done / cpu),
            "shard_reads": ds.cache.loads, "cache_hits": ds.cache.hits,
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", type=int, default=6000)
    parser.add_argument("--variants", type=int, default=5)
    parser.add_argument("--faces", type=int, default=800)
    parser.add_argument("--shard-models", type=int, default=256)
    parser.add_argument("--cache-mb", type=int, default=256)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--cases", default="block,random,unbounded,loader-sampler,loader-shuffle")
    parser.add_argument("--compression", default="none", help="none (memory-mapped), lz4 or zstd")
    parser.add_argument("--keep", type=Path, help="Write (or reuse) the dataset here.")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--no-verify", dest="verify", action="store_false", help="skip the checksums at first load")
    args = parser.parse_args()
    ctx = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp:
        path = args.keep or Path(tmp) / "tok"
        t = time.perf_counter()
        if (path / "index.json").is_file():
            report = {"dataset": "reused"}
        else:
            report = write_dataset(path, args.models, args.variants, args.faces, args.shard_models,
                                   args.compression)
            report["write_s"] = round(time.perf_counter() - t, 1)
        report.update(path=str(path), compression=args.compression, faces=args.faces, shard_models=args.shard_models, cases=[])
        for case in args.cases.split(","):
            with ctx.Pool(1, maxtasksperchild=1) as pool:
                report["cases"].append(pool.apply(_case, (str(path), case, args.cache_mb, args.seconds, args.verify)))
    if args.json:
        print(json.dumps(report))
    else:
        for k, v in report.items():
            if k != "cases":
                print(f"{k}: {v}")
        for c in report["cases"]:
            print(c)


if __name__ == "__main__":
    main()
