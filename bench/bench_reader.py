"""Reader throughput of a tokenized dataset: random-access meshes per second on one core, for the
stored tokens and with online augmentation + re-discretization (the training loader's work).

    python bench/bench_reader.py [TOKENIZED] [--seconds 3] [--json]

Without TOKENIZED it builds one from the bundled sample tree (sample -> decimate -> tokenize).
Goals: >= 50k meshes/s stored, >= 3k meshes/s augmented, per core.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from common import sample_tokenized


def build(tmp: Path) -> Path:
    return sample_tokenized(tmp)


def rate(fn, n_items: int, seconds: float) -> tuple[float, int]:
    rng = np.random.default_rng(0)
    done, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for i in rng.integers(0, n_items, 256):
            fn(int(i))
        done += 256
    return done / (time.perf_counter() - start), done


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("tokenized", nargs="?", type=Path)
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    from meshgpt_data.formats.tokenized import TokenizedDataset
    from meshgpt_data.mesh.augment import augmented_tokens

    with tempfile.TemporaryDirectory() as tmp:
        path = args.tokenized or build(Path(tmp))
        t = time.perf_counter()
        ds = TokenizedDataset(path, variant="all")
        open_s = time.perf_counter() - t
        _ = ds[0]  # first access reads the shard's arrays whole
        faces = np.array([len(m.faces) for m in ds])
        stored, n1 = rate(lambda i: ds[i], len(ds), args.seconds)
        gen = np.random.default_rng(1)

        def augmented(i: int):
            m = ds[i]
            return augmented_tokens(m.float_vertices, m.float_faces, gen, ds.levels)

        aug, n2 = rate(augmented, len(ds), args.seconds)
        report = {
            "dataset": str(path),
            "meshes": len(ds),
            "faces_per_mesh_median": float(np.median(faces)),
            "open_seconds": round(open_s, 4),
            "stored_meshes_per_s": round(stored),
            "augmented_meshes_per_s": round(aug),
            "accesses": {"stored": n1, "augmented": n2},
        }
    if args.json:
        print(json.dumps(report))
    else:
        for k, v in report.items():
            print(f"{k}: {v}")


if __name__ == "__main__":
    main()
