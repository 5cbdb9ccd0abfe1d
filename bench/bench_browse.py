"""How ``meshgpt-data browse`` scales: a synthetic decimated dataset of 30,000 models (real zarr
shards written by the project's shard writer; each model a small random triangle strip, 1-5
variants, 4 categories, a share rejected), then the time to open it and to answer list pages
(filters, paging, deep pages), model pages and mesh requests through the Flask app.

    python bench/bench_browse.py [--models 30000 --shard-size 256 --repeats 20] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from meshgpt_data.formats import spec as fmt  # noqa: E402
from meshgpt_data.formats.results import ModelResult, Variant  # noqa: E402
from meshgpt_data.formats.writer import write_shard  # noqa: E402

CATEGORIES = {"03001627": "chair", "04379243": "table", "02828884": "bench", "03636649": "lamp"}


def strip(rng: np.random.Generator, faces: int) -> tuple[np.ndarray, np.ndarray]:
    """A random triangle strip of ``faces`` triangles: (faces + 2, 3) float32, (faces, 3) int32."""
    v = (rng.random((faces + 2, 3)) - 0.5).astype(np.float32)
    i = np.arange(faces)
    return v, np.stack([i, i + 1, i + 2], 1).astype(np.int32)


def write_dataset(out: Path, models: int, shard_size: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    synsets = list(CATEGORIES)
    shards = []
    (out / fmt.SHARDS_DIR).mkdir(parents=True)
    for s, lo in enumerate(range(0, models, shard_size)):
        results = []
        for m in range(lo, min(models, lo + shard_size)):
            synset = synsets[m % 4]
            model_id = f"{synset}/{m:032x}"
            if rng.random() < 0.05:  # rejected models come on top of the kept ones
                bad_id = f"{synset}/{m:031x}r"
                results.append(ModelResult(bad_id, CATEGORIES[synset], f"{bad_id}/models/model_normalized.obj",
                                           reason="too_many_faces", detail="synthetic rejection"))
            variants = []
            for _ in range(int(rng.integers(1, 6))):
                v, f = strip(rng, int(rng.integers(4, 800)))
                variants.append(Variant(float(rng.integers(1, 61)), float(rng.random() * 0.01), v, f))
            results.append(ModelResult(model_id, CATEGORIES[synset], f"{model_id}/models/model_normalized.obj",
                                       source_faces=5000, source_vertices=2500, variants=variants))
        shards.append(write_shard(out / fmt.SHARDS_DIR, fmt.shard_name(s), results))
    index = {"format": fmt.FORMAT_NAME, "version": fmt.FORMAT_VERSION, "stage": "decimate", "source_root": None,
             "config": {"up_axis": "y"}, "complete": True, "shards": shards}
    (out / fmt.INDEX_FILE).write_text(json.dumps(index))


def timed(fetch, repeats: int) -> dict:
    """``fetch(k)``: the requests of repeat ``k``, returning their responses."""
    times = []
    for k in range(repeats):
        t = time.perf_counter()
        responses = fetch(k)
        times.append(time.perf_counter() - t)
        assert all(r.status_code == 200 for r in responses), [r.status_code for r in responses]
    a = np.array(times) * 1000
    return {"median_ms": round(float(np.median(a)), 2), "p95_ms": round(float(np.percentile(a, 95)), 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", type=int, default=30000)
    ap.add_argument("--shard-size", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--keep", type=Path, help="write the dataset here and keep it")
    args = ap.parse_args()
    from meshgpt_data.toolkit.browse import create_app, open_source

    with tempfile.TemporaryDirectory() as tmp:
        out = args.keep or Path(tmp) / "synthetic"
        t = time.perf_counter()
        if not (out / fmt.INDEX_FILE).exists():
            write_dataset(out, args.models, args.shard_size)
        written = time.perf_counter() - t
        t = time.perf_counter()
        source = open_source(out)
        opened = time.perf_counter() - t
        catalog = source.catalog
        client = create_app(source).test_client()
        n = len(catalog)

        def get(url):
            return lambda k: [client.get(url)]

        def model_and_meshes(k):  # a different model each time: nothing cached
            row = (k * 104729) % n
            return [client.get(f"/model/{row}")] + [client.get(f"/mesh/{row}/{kind}.bin") for kind in ("decimated", "quantized")]

        requests = {
            "list, first page": get("/"),
            "list, last page": get(f"/?page={-(-n // 50)}"),
            "list, category + faces range": get("/?category=chair&min_faces=100&max_faces=400"),
            "list, angle range, page 20": get("/?min_angle=20&max_angle=40&page=20"),
            "list, 500 per page": get("/?per_page=500&page=3"),
            "model page + its 2 meshes (new model each time)": model_and_meshes,
            "rejections": get("/rejections"),
        }
        t = time.perf_counter()
        rows = catalog.select(category="chair", min_faces=100, max_faces=400)
        select_ms = (time.perf_counter() - t) * 1000
        report = {
            "models": len(catalog), "shards": len(source.dataset.shard_entries), "rejected": len(source.rejections),
            "write_s": round(written, 2), "open_s": round(opened, 2),
            "select_ms (chair, 100-400 faces, %d rows)" % len(rows): round(select_ms, 3),
            **{name: timed(fetch, args.repeats) for name, fetch in requests.items()},
        }
        print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
